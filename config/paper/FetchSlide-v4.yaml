# FetchSlide-v4, DDPG+HER with uniform replay, at the paper's scale.
# The paper ran baselines' HER with 19 MPI workers x 2 rollouts, batch 256 per worker, for 200
# epochs. Here: 19 env nodes x 2 envs (38 episodes a cycle) feed one replay node, and the one
# learner trains on batches of 19 x 256 = 4864, the same samples per update as the 19 averaged
# worker gradients. Needs about 22+ cores (19 env nodes, replay, learner): spread env nodes over
# several hosts as docs/networking.md shows, or lower `workers` and keep the
# episodes-per-cycle to batch ratio. Started by scripts/run.sh or bench/suite.py --suite paper.
run:
  ros__parameters:
    workers: 19
/**:
  ros__parameters:
    env_id: FetchSlide-v4
    seed: 0
    replay_strategy: future
    replay_k: 4
env_node:
  ros__parameters:
    n_envs: 2
    noise_eps: 0.2
    random_eps: 0.3
    max_policy_lag: 1
replay_node:
  ros__parameters:
    replay_method: uniform
    capacity_transitions: 1000000
learner_node:
  ros__parameters:
    n_epochs: 200
    n_cycles: 50
    n_batches: 40
    batch_size: 4864
    test_episodes: 380          # the paper code's count: 10 rollouts x 2 envs x 19 workers
    torch_threads: 4
