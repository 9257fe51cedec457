_target_: insconv.lit.schedules.cosine_with_warmup
interval: step
warmup_fraction: 0.05
min_lr_ratio: 0.01
