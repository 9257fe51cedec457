# @package _global_
# Table 6 ablation: m32 without the temporal consistency loss.
defaults:
  - synthetic_m32
  - override /loss: no_consistency

tags: [synthetic, m32, no_consistency]
