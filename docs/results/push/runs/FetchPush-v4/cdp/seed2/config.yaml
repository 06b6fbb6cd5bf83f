# FetchPush-v4, DDPG+HER+CDP: trajectories replayed by the rank of their complementary density (V-GMM refitted each epoch).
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
    replay_method: cdp
    capacity_transitions: 1000000
    rank_exponent: 1.0         # 1 = the paper; p proportional to rank^exponent
    density.n_components: 3    # the paper's V-GMM: 3 components, Dirichlet-distribution prior,
    density.weight_concentration_prior_type: dirichlet_distribution
    density.covariance_type: full   # full covariance, sklearn's other defaults
    density.max_iter: 100
    density.max_fit_samples: 0 # 0 = fit on the whole buffer (the paper)
learner_node:
  ros__parameters:
    n_epochs: 15
    n_cycles: 50
    n_batches: 40
    batch_size: 2048
    test_episodes: 10
    torch_threads: 1            # 2 threads oversubscribe 2 cores shared with env nodes: 10x slower
