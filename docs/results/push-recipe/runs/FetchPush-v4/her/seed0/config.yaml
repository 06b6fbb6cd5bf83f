# The run's config: its layered files and --set overrides, merged.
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
    test_episodes: 100
    torch_threads: 2
