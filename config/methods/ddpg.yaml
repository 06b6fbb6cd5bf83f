# Plain DDPG (no HER: goals are never relabelled), uniform replay, on top of a task's base
# config: the paper's baseline without hindsight.
#   scripts/run.sh config/FetchPush-v4.yaml config/methods/ddpg.yaml
/**:
  ros__parameters:
    replay_strategy: none
