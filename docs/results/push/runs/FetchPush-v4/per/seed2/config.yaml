# FetchPush-v4, DDPG+HER+PER: transitions replayed by |TD error| (proportional, sum-tree), importance-weighted.
# Sized to learn on a 2-core machine.
# One worker with 2 episodes a cycle does not learn Push (the paper used 19 MPI workers):
# 2 env nodes x 8 envs give 16 episodes a cycle, trained with batches of 2048.
run:
  ros__parameters:
    workers: 2
/**:
  ros__parameters:
    env_id: FetchPush-v4
    seed: 0
    replay_strategy: future
    replay_k: 4
env_node:
  ros__parameters:
    n_envs: 8
    noise_eps: 0.2
    random_eps: 0.3
    max_policy_lag: 1
replay_node:
  ros__parameters:
    replay_method: per
    capacity_transitions: 1000000
    per_alpha: 0.6
    per_beta0: 0.4
    per_beta_steps: 30000      # n_epochs x n_cycles x n_batches: beta reaches 1 at the end
    per_eps: 0.000001
learner_node:
  ros__parameters:
    n_epochs: 15
    n_cycles: 50
    n_batches: 40
    batch_size: 2048
    test_episodes: 10
    torch_threads: 1            # 2 threads oversubscribe 2 cores shared with env nodes: 10x slower
