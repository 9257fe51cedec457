# INS-Conv objective (insconv.losses.InsConvLoss): the paper's terms and margins; two settings
# differ from the paper for the CPU main job (docs/TRAINING.md, "What limits the main job").
_target_: insconv.losses.InsConvLoss
semantic_weight: 1.0
discriminative_weight: 0.25   # paper 1.0: at 1.0 it takes most of the 16 shared channels early on
uncertainty_weight: 1.0
consistency_weight: 1.0
delta_v: 0.1
delta_d: 1.5
pull_weight: 1.0
push_weight: 1.0
reg_weight: 0.001
consistency_delta_v: 0.1
uncertainty_threshold: 0.8
uncertainty_pos_weight: null
class_weights: null
class_balance: 0.5       # CE weights (median_f / f_c)^p from the training split's voxel counts (0: none)
detach_complete: false   # true: Eq. 9 targets detached; drifts the embeddings (see insconv/losses/consistency.py)
