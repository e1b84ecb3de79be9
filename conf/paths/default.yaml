root_dir: ${hydra:runtime.cwd}
data_dir: ${oc.env:KBR_DATA_DIR,${paths.root_dir}/data}
log_dir: ${oc.env:KBR_LOG_DIR,${paths.root_dir}/outputs}
output_dir: ${hydra:runtime.output_dir}
