_target_: torch.optim.AdamW
lr: 0.002
weight_decay: 0.0001
betas: [0.9, 0.999]
