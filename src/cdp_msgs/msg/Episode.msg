# One finished episode (a trajectory of horizon T) from one environment of an env node.
# Arrays are flat, row-major, float32: reshape with the dimensions below.

# Name of the env node that produced the episode (its ROS node name).
string source
# Start time of the source's process (ns since the epoch): a restarted env node counts its
# sequence from 0 again under a new incarnation.
uint64 incarnation
# Per-incarnation sequence number, 0, 1, 2, ... in publishing order; gaps mean lost episodes.
# (source, incarnation, sequence) identifies an episode: a repeat of one is refused.
uint64 sequence
# Version of the PolicyParams the episode was collected with; -1 when acting uniformly at random.
int64 policy_version
# Gymnasium id of the task, e.g. FetchPush-v4; the replay node rejects a mismatch with its own.
string env_id
# Number of steps T in the episode.
uint32 horizon
# Length of one observation vector.
uint32 obs_dim
# Length of one goal vector (achieved and desired goals have the same length).
uint32 goal_dim
# Length of one action vector.
uint32 action_dim
# Observations o_0 .. o_T: (T+1) x obs_dim.
float32[] observations
# Achieved goals ag_0 .. ag_T: (T+1) x goal_dim.
float32[] achieved_goals
# Desired goal at each step g_0 .. g_{T-1}: T x goal_dim (constant within an episode for these tasks).
float32[] desired_goals
# Actions u_0 .. u_{T-1}, in [-1, 1]: T x action_dim.
float32[] actions
# info['is_success'] after each step: T values.
bool[] is_success

# The run this message belongs to (cdp_core.auth.run_id_of: a hash of the run's secret key,
# also the ROS namespace /cdp_<run_id> of its nodes). Empty from a node started without a key.
string run_id
# HMAC-SHA256 (32 bytes) over every other field, made with the run's key (cdp_core.auth): a
# node with the key refuses the message when it does not verify. Empty when run_id is.
uint8[] auth
