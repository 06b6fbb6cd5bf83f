# TD3 on LayerNorm networks at a fixed update-to-data ratio, on top of a task's base config
# (and a replay method's):
#   scripts/run.sh config/FetchPush-v4.yaml config/learners/td3.yaml [config/methods/cdp.yaml]
# Twin critics, clipped target-policy noise, the actor updated every second update; targets
# averaged with each of those actor updates (target_update_interval 1 counts td3's actor
# updates; polyak 0.995), as TD3 does, instead of once per cycle. The
# ratio replaces n_batches: 0.25 updates of 512 transitions per env step, 128
# sample-gradients per env step (baselines' FetchPush sizes: 40 x 2048 per 800 steps, 102).
learner_node:
  ros__parameters:
    algorithm: td3
    device: auto               # the GPU where torch sees one (a log line says which)
    layer_norm: true
    updates_per_step: 0.25
    batch_size: 512
    target_update_interval: 1
    polyak: 0.995
