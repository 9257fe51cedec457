# Ablation (paper Table 6): no temporal consistency term.
defaults:
  - default
  - _self_

consistency_weight: 0.0
