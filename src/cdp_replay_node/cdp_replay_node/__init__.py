"""Replay node: stores episodes and serves HER-relabelled (prioritized) batches."""
