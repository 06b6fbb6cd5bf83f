# FetchPush-v4, DDPG+HER with uniform replay, sized to learn on a 2-core machine.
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
    replay_method: uniform
    capacity_transitions: 1000000
learner_node:
  ros__parameters:
    n_epochs: 15
    n_cycles: 50
    n_batches: 40
    batch_size: 2048
    test_episodes: 100          # 50 per env node: a success rate +-0.05 (1 s.e.) near 50%
    # 2 threads, with the learner's passive OpenMP waits: 1.31x faster epochs than 1 thread
    # on 2 cores shared with the env nodes, 1.43x with the env nodes' indexed look-ups
    # (bench/bench_stack.py, 2026-12-13).
    torch_threads: 2
