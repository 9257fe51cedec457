# @package _global_
# m64 on ScanNet v2 at 2 cm (4 GPUs).
defaults:
  - scannet_m32
  - override /model: m64

tags: [scannet, m64]
