"""Learner node: DDPG+HER training, policy publishing, epoch reports and checkpoints."""
