"""Synthetic data: seeded furnished rooms (Sweet Home 3D furniture), handheld camera
trajectories, ray-cast RGB-D frames, and the end-to-end build of the embedded data set."""
