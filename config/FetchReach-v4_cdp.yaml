# FetchReach-v4, DDPG+HER+CDP: the smoke test of the CDP path.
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
    replay_method: cdp
    capacity_transitions: 1000000
learner_node:
  ros__parameters:
    n_epochs: 5
    n_cycles: 10
    n_batches: 40
    batch_size: 256
    test_episodes: 10
    stop_success: -1.0
