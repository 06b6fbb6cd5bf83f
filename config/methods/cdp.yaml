# DDPG+HER+CDP, on top of a task's base config:
#   scripts/run.sh config/FetchPush-v4.yaml config/methods/cdp.yaml
# Trajectories are replayed by the rank of their complementary density under a V-GMM refitted
# on the whole buffer at each epoch end. The model's settings default to the paper's
# (3 components, Dirichlet-distribution prior, full covariance; see `ros2 param describe
# /replay_node density.n_components` or cdp_core.density.DensityConfig); set density.* here or
# in a task's file to change them (e.g. density.max_fit_samples to bound Hand refits).
replay_node:
  ros__parameters:
    replay_method: cdp
