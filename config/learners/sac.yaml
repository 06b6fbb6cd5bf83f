# SAC (a tanh-Gaussian actor, twin critics, a learned entropy temperature) on LayerNorm
# networks at a fixed update-to-data ratio, on top of a task's base config (and a replay
# method's):
#   scripts/run.sh config/FetchPush-v4.yaml config/learners/sac.yaml [config/methods/cdp.yaml]
# The env nodes act with the actor's mean and explore with their own noise, as for every
# learner (docs/contract.md). Ratio and targets as config/learners/td3.yaml's.
learner_node:
  ros__parameters:
    algorithm: sac
    device: auto               # the GPU where torch sees one (a log line says which)
    layer_norm: true
    updates_per_step: 0.25
    batch_size: 512
    target_update_interval: 1
    polyak: 0.995
