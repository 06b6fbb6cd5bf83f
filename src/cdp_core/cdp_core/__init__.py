"""ROS-free core of the CDP training stack.

No module here imports ROS: plain Python and numpy, with torch in the learner's modules
(agent, trainer, export's writers), scikit-learn in density, gymnasium in envs, rollout and
calibrate, onnxruntime in deploy. The nodes in cdp_env_node, cdp_replay_node,
cdp_learner_node and cdp_policy_node are thin adapters around them (docs/layout.md).
"""
