# A run for examples/point_mass_driver.py: no env node of the stack's; the robot driver
# `point_mass` announces the task PointMass2D and delivers 2 episodes a cycle (its n_envs).
# scripts/run.sh prints how to start the driver in the run's namespace with its key.
run:
  ros__parameters:
    workers: 0
    drivers: [point_mass]
    driver_episodes_per_cycle: 2
/**:
  ros__parameters:
    env_id: PointMass2D
    seed: 0
    replay_strategy: future
    replay_k: 4
replay_node:
  ros__parameters:
    replay_method: uniform
    capacity_transitions: 1000000
learner_node:
  ros__parameters:
    n_epochs: 5
    n_cycles: 10
    # 20 updates of 256 and 3x128 networks: 0.95 test success by epoch 2 on seeds 0-2, a
    # third of the CPU of 40 updates of 3x256 (docs/measurements.md).
    n_batches: 20
    batch_size: 256
    hidden_size: 128
    test_episodes: 10       # the driver's test_rollouts
    stop_success: -1.0
