# MHER(lambda) (arXiv 2102.12962) on today's DDPG+HER, on top of a task's base config:
#   scripts/run.sh config/FetchPush-v4.yaml config/learners/mher.yaml
# The critic's target averages the 1- and 2-step relabelled returns (each bootstrapped from
# the target networks, cut at the episode's end) with weights 1 and 0.7: the authors'
# FetchPush command line (--n_step 2 --lamb 0.7). Everything else is the base config's: the
# same networks and 40 updates of 2048 per 800 env steps; each update evaluates the target
# networks on one more batch of observations.
learner_node:
  ros__parameters:
    n_step: 2
    n_step_lambda: 0.7
