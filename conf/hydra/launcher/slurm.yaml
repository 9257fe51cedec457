# SLURM through hydra-submitit-launcher (pip install 'insconv[slurm]'):
#   python train.py -m hydra/launcher=slurm hydra.launcher.partition=<p> trainer=gpu model=m32
# Locally, the plugin's own submitit_local launcher runs the same jobs as subprocesses:
#   python train.py -m hydra/launcher=submitit_local ...
defaults:
  - submitit_slurm

timeout_min: 1440
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 32
partition: null
account: null
qos: null
constraint: null
array_parallelism: 16
setup: []
additional_parameters: {}
