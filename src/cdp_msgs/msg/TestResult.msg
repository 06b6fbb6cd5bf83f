# Deterministic test rollouts (no exploration noise) of one env node at an epoch end.

# Name of the env node that ran the rollouts.
string source
# Epoch whose end-of-epoch policy was tested (PolicyParams.test_epoch).
int64 epoch
# Version of the tested policy.
int64 policy_version
# The request this result answers: the learner incarnation and the sequence of the
# PolicyParams that asked for it (PolicyParams.incarnation, .sequence). The learner counts a
# result only for its own open request, and one result per source and request.
uint64 learner_incarnation
uint64 policy_sequence
# Start time (ns since the epoch) of the process that ran the rollouts.
uint64 incarnation
# Number of test episodes run.
uint32 episodes
# Fraction of them successful at their last step, in [0, 1].
float64 success_rate
# Mean undiscounted return of the test episodes.
float64 mean_return

# The run this message belongs to (cdp_core.auth.run_id_of: a hash of the run's secret key,
# also the ROS namespace /cdp_<run_id> of its nodes). Empty from a node started without a key.
string run_id
# HMAC-SHA256 (32 bytes) over every other field, made with the run's key (cdp_core.auth): a
# node with the key refuses the message when it does not verify. Empty when run_id is.
uint8[] auth
