# Weights & Biases, offline by default (no account needed; `wandb sync <dir>` uploads later).
wandb:
  _target_: lightning.pytorch.loggers.wandb.WandbLogger
  save_dir: ${paths.output_dir}
  offline: true
  project: insconv
  name: ${task_name}
  group: ""
  tags: ${tags}
  job_type: ""
  log_model: false
