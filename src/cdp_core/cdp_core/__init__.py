"""ROS-free core of the CDP training stack.

Every module here is plain Python + numpy (ddpg.py also torch); the ROS nodes in
cdp_env_node, cdp_replay_node and cdp_learner_node are thin adapters around them.
"""
