"""python -m cdp_tools.ros2cli"""
import sys

from .cli import main

sys.exit(main())
