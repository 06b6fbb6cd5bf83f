# A task as its episodes' producer announces it: everything the replay node and the learner
# need to store, check and learn from its episodes, so that neither needs the simulator.
# Every env node (and any robot driver) publishes one on the `task_spec` topic with a
# TRANSIENT_LOCAL, RELIABLE, KEEP_LAST 1 publisher, so that a node started later gets it. A
# replay node or learner serves the first valid spec it gets under its configured task id and
# refuses, with the reason and once per publisher, a spec that differs from it, and then that
# publisher's episodes.

# The announcing node's name: an episode's source (Episode.source) is checked against it.
string source
# Task id: a gymnasium id (FetchPush-v4, PointMaze_UMaze-v3) or a driver's own name. It must
# equal the run's env_id and every Episode.env_id of the task.
string task_id
# Episode length T (steps); an episode has T actions and T+1 observations.
uint32 horizon
# Lengths of one observation, one goal (achieved and desired) and one action vector.
uint32 obs_dim
uint32 goal_dim
uint32 action_dim
# Actions lie in [-max_abs_action, max_abs_action] in every dimension (the actor's output scale).
float64 max_abs_action
# Plausible bounds: an episode with |observation| or |goal| above them is refused. inf: no
# bound (only finiteness is checked; the nodes warn).
float64 max_abs_observation
float64 max_abs_goal

# Success rule of the task, which HER's relabelled rewards follow (reward 0 on success, else -1;
# whatever reward numbers the task itself uses):
#   "distance": success when |achieved_goal - desired_goal| (Euclidean) <= distance_threshold;
#   "hand": goals are a position (3) and a quaternion (4, w first); success when the position
#     distance < distance_threshold (if use_position) and the rotation angle between the
#     quaternions < rotation_threshold radians (if use_rotation), the achieved goal's rotation
#     about z replaced by the desired goal's first if ignore_z_rotation (the Pen tasks).
string success_rule
float64 distance_threshold
float64 rotation_threshold
bool use_position
bool use_rotation
bool ignore_z_rotation

# The run this message belongs to (cdp_core.auth.run_id_of: a hash of the run's secret key,
# also the ROS namespace /cdp_<run_id> of its nodes). Empty from a node started without a key.
string run_id
# HMAC-SHA256 (32 bytes) over every other field, made with the run's key (cdp_core.auth): a
# node with the key refuses the message when it does not verify. Empty when run_id is.
uint8[] auth
