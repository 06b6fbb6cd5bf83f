# Recipe search, lever 2 (issue 47): mrl's exploration on top of a task's base config:
#   scripts/run.sh config/FetchPush-v4.yaml config/learners/explore.yaml
# 20% uniformly random actions (the base: 30%), Gaussian noise 0.1 (0.2), and each env node's
# first 5,000 env steps uniformly random (10,000 for the base's 2 env nodes, mrl's 10k initial
# random steps). Same compute as the base.
env_node:
  ros__parameters:
    random_eps: 0.2
    noise_eps: 0.1
    initial_random_steps: 5000
