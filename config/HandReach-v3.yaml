# HandReach-v3 (the HER paper's seventh task: the Shadow hand's five fingertips to goal
# positions, 15-dim goals, success within 1 cm each on average), DDPG+HER with uniform replay,
# FetchPush's sizes. Its success rule (distance 0.01) is the env's own; the bounds were
# measured by `python -m cdp_core.calibrate HandReach-v3 --episodes 6` (2026-12-18:
# |observation| <= 13.5, |goal| <= 1.08) with a 10x margin.
run:
  ros__parameters:
    workers: 2
/**:
  ros__parameters:
    env_id: HandReach-v3
    seed: 0
    replay_strategy: future
    replay_k: 4
env_node:
  ros__parameters:
    n_envs: 2
    noise_eps: 0.2
    random_eps: 0.3
    max_policy_lag: 1
    task.max_abs_observation: 140.0
    task.max_abs_goal: 11.0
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
