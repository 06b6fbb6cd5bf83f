# The run's config: its layered files and --set overrides, merged.
run:
  ros__parameters:
    workers: 2
/**:
  ros__parameters:
    env_id: FetchPush-v4
    seed: 0
    replay_strategy: future=0.4,actual=0.4,warmup=25000
    replay_k: 4
env_node:
  ros__parameters:
    n_envs: 8
    noise_eps: 0.1
    random_eps: 0.2
    max_policy_lag: 1
    initial_random_steps: 5000
replay_node:
  ros__parameters:
    replay_method: uniform
    capacity_transitions: 1000000
learner_node:
  ros__parameters:
    n_epochs: 8
    n_cycles: 50
    n_batches: 40
    batch_size: 2048
    test_episodes: 100
    torch_threads: 2
    target_update_interval: 10
    polyak: 0.95
