# AntMaze_UMaze-v5 (gymnasium-robotics: the 8-joint MuJoCo ant must walk to a goal in a
# U-shaped maze; 700 steps), DDPG+HER with uniform replay. Success (|torso xy - goal| <= 0.45)
# is the env's own rule, stated in cdp_core.envs; the bounds were measured by
# `python -m cdp_core.calibrate AntMaze_UMaze-v5 --episodes 6` (2026-12-18: |observation| <=
# 16.6, |goal| <= 5.33) with a 10x margin. A hard task for flat DDPG+HER: expect little success
# at this machine's budgets; it is here to show that the stack trains any goal env.
run:
  ros__parameters:
    workers: 2
/**:
  ros__parameters:
    env_id: AntMaze_UMaze-v5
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
    task.max_abs_observation: 170.0
    task.max_abs_goal: 53.0
replay_node:
  ros__parameters:
    replay_method: uniform
    capacity_transitions: 1000000
learner_node:
  ros__parameters:
    n_epochs: 50
    n_cycles: 50
    n_batches: 40
    batch_size: 1024
    test_episodes: 20
