"""Online TSDF reconstruction on a fixed voxel grid, with per-frame change sets and mesh label
transfer."""
