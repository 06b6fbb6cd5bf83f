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
    n_batches: 40
    batch_size: 256
    # 3x128 networks learn FetchReach as 3x256 do (seeds 0-2, in one process: 0.9 success
    # after 2000 steps for 128, 0.7-1.0 for 256) for 40% less learner CPU.
    hidden_size: 128
    test_episodes: 10
    stop_success: -1.0
