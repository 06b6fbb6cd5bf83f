"""The runtime bridge between cdp_core and ROS that every node imports: message <-> numpy
conversions and the stack's QoS (convert), parameter declaration from config dataclasses and
spinning helpers (nodeutil)."""
