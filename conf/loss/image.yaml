# Per-pixel cross-entropy of the 2D network (insconv.lit.image_module.ImageSegLitModule).
class_balance: 0.5        # CE weights (median_f / f_c)^p from the training frames' pixel counts (0: none)
class_weights: null
