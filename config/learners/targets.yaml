# Recipe search, lever 3 (issue 47): mrl's target settings on top of a task's base config:
#   scripts/run.sh config/FetchPush-v4.yaml config/learners/targets.yaml
# Targets moved 5% every 10 updates (the base: 5% once per cycle of 40 updates, so 4x
# faster per env step here). Same compute as the base. Not mrl's action penalty of 0.01:
# with this learner (the base's 1.0 on the mean squared action / max_action) it stopped
# FetchReach from learning: 0.0 test success in each of 5 epochs, one seed, in one process
# (bench/bench_recipe.py, 2026-12-25), where the base reaches 1.0 in the second.
learner_node:
  ros__parameters:
    target_update_interval: 10
    polyak: 0.95
