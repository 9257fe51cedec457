# INS-Conv objective (insconv.losses.InsConvLoss); paper values.
_target_: insconv.losses.InsConvLoss
semantic_weight: 1.0
discriminative_weight: 1.0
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
class_balance: 0.0      # > 0: CE weights (median_f / f_c)^p from the training split's voxel counts (null class_weights)
detach_complete: false   # true: Eq. 9 targets detached; drifts the embeddings (see insconv/losses/consistency.py)
