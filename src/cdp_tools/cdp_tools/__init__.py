"""Tools of the CDP stack shared by its nodes, and its command line.

``python -m cdp_tools.ros2cli ...`` is the project's own ``ros2`` command (ros2cli is not
installable here); see :mod:`cdp_tools.ros2cli`.
"""
