"""MuJoCo simulation node: runs N environments with the newest policy and publishes finished episodes."""
