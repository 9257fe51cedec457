# root_dir: the repository (train.py / eval.py export INSCONV_ROOT); every path derives from it.
root_dir: ${oc.env:INSCONV_ROOT,.}
data_dir: ${paths.root_dir}/data
log_dir: ${paths.root_dir}/logs
output_dir: ${hydra:runtime.output_dir}
