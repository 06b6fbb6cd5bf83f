# One control step's observation of a goal task, as a robot (or the sim bridge, cdp_env_node
# sim_robot) reports it on `observation`; the policy node answers each with a PolicyCommand.
# Arrays are float32, raw as the task gives them (the task's TaskSpec says their lengths and
# bounds).

# When the observation was measured. The policy node holds (PolicyCommand.hold) when it is
# older than its max_observation_age_s on arrival, or from the future by more than that.
builtin_interfaces/Time stamp
# The publisher's step counter (0, 1, 2, ...): echoed in the command that answers it, so a
# robot matches commands to observations.
uint64 sequence
# The task's observation vector (obs_dim values).
float32[] observation
# The goal the robot has achieved now (goal_dim values): the per-goal action's success and
# distance are measured on it.
float32[] achieved_goal
# The goal to act towards (goal_dim values); in a per-goal action the action's goal replaces it.
float32[] desired_goal
