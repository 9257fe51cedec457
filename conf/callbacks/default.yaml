defaults:
  - model_checkpoint
  - lr_monitor
  - progress_bar
  - _self_

model_checkpoint:
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  monitor: val/miou
  mode: max
  save_last: true
  auto_insert_metric_name: false
