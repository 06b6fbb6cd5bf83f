# DDPG+HER+PER, on top of a task's base config:
#   scripts/run.sh config/FetchPush-v4.yaml config/methods/per.yaml
# Transitions are replayed by |TD error| (proportional, sum-tree) with importance weights;
# alpha 0.6, beta from 0.4 to 1 over the run's updates (the run script sets per_beta_steps to
# n_epochs x n_cycles x n_batches), eps 1e-6: cdp_core.replay.ReplayConfig's defaults.
replay_node:
  ros__parameters:
    replay_method: per
