# Recipe search, lever 1 (issue 47): relabelling as mrl's FetchPush benchmark does
# (futureactual_2_2), on top of a task's base config, everything else the base's:
#   scripts/run.sh config/FetchPush-v4.yaml config/learners/relabel.yaml
# 40% of each batch's goals a future achieved goal of the transition's own episode, 40% a
# desired goal of any stored episode ("actual"), 20% kept; future only (80%) until 25,000
# env steps are stored. Same compute as the base (102 sample-gradients per env step).
/**:
  ros__parameters:
    replay_strategy: future=0.4,actual=0.4,warmup=25000
