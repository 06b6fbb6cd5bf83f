# The run's config: its layered files and --set overrides, merged.
run:
  ros__parameters:
    workers: 2
/**:
  ros__parameters:
    env_id: PointMaze_UMaze-v3
    seed: 0
    replay_strategy: future
    replay_k: 4
env_node:
  ros__parameters:
    n_envs: 2
    noise_eps: 0.2
    random_eps: 0.3
    max_policy_lag: 1
    task.env_kwargs: '{"continuing_task": true, "reset_target": false}'
    task.max_abs_observation: 29.0
    task.max_abs_goal: 14.0
replay_node:
  ros__parameters:
    replay_method: uniform
    capacity_transitions: 1000000
learner_node:
  ros__parameters:
    n_epochs: 30
    n_cycles: 25
    n_batches: 40
    batch_size: 256
    test_episodes: 20
