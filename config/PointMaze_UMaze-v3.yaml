# PointMaze_UMaze-v3 (gymnasium-robotics: a 2-D ball in a U-shaped maze must reach a goal
# cell; 300 steps), DDPG+HER with uniform replay. The goal stays put within an episode
# (continuing_task: the episode goes on after a success, so its last step says whether the
# ball stayed at the goal). Success (|ball - goal| <= 0.45) is the env's own rule, stated in
# cdp_core.envs since the env does not expose it; the bounds were measured by
# `python -m cdp_core.calibrate PointMaze_UMaze-v3 --episodes 6` (2026-12-18: |observation|
# <= 2.85, |goal| <= 1.41) with a 10x margin.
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
