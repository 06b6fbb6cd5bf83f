# The actor network and everything an env node needs to act with it, without torch.
# The actor is an MLP: input = concat(clip((o - obs_mean)/obs_std), clip((g - goal_mean)/goal_std)),
# hidden layers h = activation(W h + b), or activation(LayerNorm(W h + b)) with layer_norm,
# then a tanh output scaled by max_action (docs/contract.md, "Acting with a policy"). Whatever
# the learner (ddpg, td3, sac), this is its deterministic action: a stochastic actor sends
# its mean.

# Monotonic policy version: the number of training cycles the learner has completed (0 = initial weights).
int64 version
# The learner process's incarnation: its start time (ns since the epoch), or one above the
# previous incarnation's when the clock says less. A restarted learner, which starts again
# from its checkpoint's version, has a new, higher one: env nodes then count their lead anew.
uint64 incarnation
# This message's number among the learner incarnation's publications: 0, 1, 2, ... (a test
# request is a publication of its own). Followers take a policy only when (incarnation,
# sequence) is above every one they took before and not below the floor the learner confirmed
# to them (srv/CurrentPolicy): a recorded policy sent again is never acted on (docs/contract.md,
# "Every message fresh"). Learner incarnations only rise: a restarted learner's is above the
# one it replaces (cdp_core.freshness.next_incarnation).
uint64 sequence
# Gymnasium id of the task the policy was trained on.
string env_id
# When >= 0, env nodes run their deterministic test rollouts with this policy and report a
# TestResult tagged with this epoch; -1 for an ordinary update.
int64 test_epoch
# Layer widths from input to output, e.g. [obs_dim + goal_dim, 256, 256, 256, action_dim].
uint32[] layer_sizes
# All weights and biases, layer by layer: W_i (out x in, row-major) then b_i (out); with
# layer_norm, each hidden layer's b_i is followed by its LayerNorm scale (out) and shift (out).
float32[] weights
# Hidden-layer activation: relu, gelu (tanh approximation:
# 0.5 x (1 + tanh(0.7978845608 (x + 0.044715 x^3)))), elu, silu (x sigmoid(x)) or tanh.
string activation
# True: every hidden layer normalizes W h + b over its units, (z - mean) / sqrt(var + 1e-5)
# (var the biased variance), times the scale plus the shift, before the activation.
bool layer_norm
# Observation normalizer: mean and standard deviation, obs_dim each.
float32[] obs_mean
float32[] obs_std
# Goal normalizer: mean and standard deviation, goal_dim each.
float32[] goal_mean
float32[] goal_std
# Normalized inputs are clipped to [-clip_obs, clip_obs].
float32 clip_obs
# Actions are max_action * tanh(.) and lie in [-max_action, max_action].
float32 max_action

# The run this message belongs to (cdp_core.auth.run_id_of: a hash of the run's secret key,
# also the ROS namespace /cdp_<run_id> of its nodes). Empty from a node started without a key.
string run_id
# HMAC-SHA256 (32 bytes) over every other field, made with the run's key (cdp_core.auth): a
# node with the key refuses the message when it does not verify. Empty when run_id is.
uint8[] auth
