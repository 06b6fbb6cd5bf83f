"""A replay method written outside the stack, against cdp_core.samplers' contract only: the
tests load it as `replay_method: cdp_test_samplers.recent:RecentWindow`."""
