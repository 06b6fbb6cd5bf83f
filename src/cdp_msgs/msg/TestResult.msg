# Deterministic test rollouts (no exploration noise) of one env node at an epoch end.

# Name of the env node that ran the rollouts.
string source
# Epoch whose end-of-epoch policy was tested (PolicyParams.test_epoch).
int64 epoch
# Version of the tested policy.
int64 policy_version
# Number of test episodes run.
uint32 episodes
# Fraction of them successful at their last step, in [0, 1].
float64 success_rate
# Mean undiscounted return of the test episodes.
float64 mean_return
