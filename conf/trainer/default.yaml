_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
min_epochs: 1
max_epochs: 40
accelerator: cpu
devices: 1
precision: 32-true
check_val_every_n_epoch: 2
log_every_n_steps: 8
num_sanity_val_steps: 0
gradient_clip_val: 10.0
deterministic: false      # the sparse engine is deterministic by construction
benchmark: false
enable_model_summary: true
