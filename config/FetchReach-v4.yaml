# FetchReach-v4, DDPG+HER with uniform replay: the smoke test (reaches 100% within an epoch).
# A ROS params file keyed by node name; scripts/run.sh also reads the `run` section.
run:
  ros__parameters:
    workers: 1                 # env nodes started by scripts/run.sh
/**:
  ros__parameters:
    env_id: FetchReach-v4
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
    n_epochs: 5
    n_cycles: 10
    # 20 updates of 256 a cycle and 3x128 networks learn FetchReach as 40 updates of 3x256
    # did, for 60% less CPU (seeds 0-2 in one process; docs/measurements.md).
    n_batches: 20
    batch_size: 256
    hidden_size: 128
    test_episodes: 10
    stop_success: -1.0
