# CDP density-model statistics, published by the replay node after each refit.

# Epoch whose end triggered the refit.
int64 epoch
# Fit figures of the variational Gaussian mixture.
float64 fit_time_s
uint32 fit_iterations
bool converged
# Mixture components whose weight exceeds the configured threshold.
uint32 effective_components
# Trajectories the model was fitted on, and trajectories stored when the new priorities were
# swapped in.
uint64 fit_samples
uint64 stored_episodes
# Variational lower bound of the fit.
float64 lower_bound
# Log density of the stored trajectories: min, mean, max.
float64 log_density_min
float64 log_density_mean
float64 log_density_max
# Largest replay probability of a single trajectory, and the effective number of trajectories
# 1 / sum(p^2) of the replay distribution (N for uniform replay).
float64 max_probability
float64 effective_trajectories
