# @package _global_
# Base debug overlay: one CPU process, no loggers, verbose Hydra.
task_name: debug
callbacks: null
logger: null
hydra:
  job_logging:
    root:
      level: DEBUG
trainer:
  max_epochs: 1
  accelerator: cpu
  devices: 1
  detect_anomaly: true
data:
  num_workers: 0
  persistent_workers: false
