# FetchPickAndPlace-v4, DDPG+HER with uniform replay, sized for a 2-core machine: the
# FetchPush-v4 config's shape (2 env nodes x 8 envs = 16 episodes a cycle, 40 updates of batch
# 2048 a cycle, 40k environment steps an epoch). n_epochs is a first guess; the pickandplace
# suite caps it with the budget measured for this task (bench/suite.py says how).
run:
  ros__parameters:
    workers: 2
/**:
  ros__parameters:
    env_id: FetchPickAndPlace-v4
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
    n_epochs: 50
    n_cycles: 50
    n_batches: 40
    batch_size: 2048
    test_episodes: 100          # 50 per env node: a success rate +-0.05 (1 s.e.) near 50%
    torch_threads: 2            # as config/FetchPush-v4.yaml (bench/bench_stack.py)
