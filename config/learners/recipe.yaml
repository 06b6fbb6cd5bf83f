# Recipe search (issue 47): the cheap levers of mrl's FetchPush recipe together, on top of a
# task's base config, at the base's compute (102 sample-gradients per env step; the search's
# bound is 200: `--set learner_node.n_batches=78` gives 199.7 with FetchPush's 800 env steps
# a cycle and batches of 2048):
#   scripts/run.sh config/FetchPush-v4.yaml config/learners/recipe.yaml
# relabel.yaml's goals, explore.yaml's exploration and targets.yaml's targets. Not mrl's:
# its 3x512 LayerNorm networks, its action penalty of 0.01 (see targets.yaml) and its 1,000
# sample-gradients per env step.
/**:
  ros__parameters:
    replay_strategy: future=0.4,actual=0.4,warmup=25000
env_node:
  ros__parameters:
    random_eps: 0.2
    noise_eps: 0.1
    initial_random_steps: 5000
learner_node:
  ros__parameters:
    target_update_interval: 10
    polyak: 0.95
