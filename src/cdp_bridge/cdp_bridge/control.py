"""The names and QoS of a robot's control loop, shared by the policy node and the robots that
talk to it (cdp_env_node sim_robot, a user's driver): fixed names in the node's namespace
(remap to rename)."""
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

OBSERVATION_TOPIC = "observation"
"""cdp_msgs/GoalObservation, the robot's each control step."""
COMMAND_TOPIC = "command"
"""cdp_msgs/PolicyCommand, the policy node's answer to each observation."""
ACTION_NAME = "reach_goal"
"""cdp_msgs/action/ReachGoal, per-goal control."""
# A control loop wants the newest observation and every command delivered: a small reliable
# queue (best-effort subscribers match a reliable publisher too).
CONTROL_QOS = QoSProfile(depth=4, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE)
