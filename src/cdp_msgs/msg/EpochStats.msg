# Per-epoch training figures, published by the learner at each epoch end (also in its CSV).

# Epoch number, from 0.
int64 epoch
# Mean test success rate over all TestResults of this epoch; NaN when none arrived in time.
float64 test_success_rate
# Number of test episodes behind test_success_rate.
uint32 test_episodes
# Mean critic (TD) loss and actor loss over the epoch's updates.
float64 critic_loss
float64 actor_loss
# Mean Q(s, pi(s)) on the training batches.
float64 mean_q
# Totals since the start of training (including resumed epochs).
uint64 episodes
uint64 env_steps
uint64 updates
# Wall-clock seconds of this epoch and since the run started.
float64 epoch_time_s
float64 wall_time_s
# Episodes in the replay buffer after this epoch.
uint64 buffer_episodes
# Policy version at the end of this epoch.
int64 policy_version
# Where this epoch's time went: waiting for the cycle's episodes (rate limiter), waiting for
# SampleBatch answers, DDPG updates, and testing (from the test policy's publication to the
# last TestResult counted, or the learner's test_timeout_s; the CDP refit runs meanwhile).
float64 wait_episodes_s
float64 wait_batches_s
float64 train_s
float64 test_s
# Pearson correlation, over the trajectories trained on this epoch, between each trajectory's
# complementary density and its mean |TD error| (the paper's Figure 4); NaN when not available
# (replay methods other than cdp, or no density model yet).
float64 density_td_correlation
# Seconds the replay node's last density refit took (0 when it fits none).
float64 refit_time_s
# Mean importance weight that scaled the critic loss over the epoch's updates (PER's
# importance sampling; exactly 1 for the other replay methods).
float64 mean_importance_weight
# What the learner spent this epoch, per env step taken in: sample-gradients (updates x batch
# size), and the learner process's CPU-seconds and GPU-seconds in its updates (0 on a CPU).
float64 sample_gradients_per_step
float64 learner_cpu_s_per_step
float64 learner_gpu_s_per_step
# Where the run is: the epochs it is planned to have, and the seconds left to its end at the
# rates measured so far (cycle durations and the last test's; 0 after the last epoch).
int64 n_epochs
float64 run_eta_s
