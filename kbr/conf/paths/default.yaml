# The working directory the command runs in. Not ${hydra:runtime.cwd}: hydra.sweep.dir is built from
# these paths and a multirun resolves it (launcher, callbacks) before Hydra's runtime config exists.
root_dir: ${kbr.cwd:}
data_dir: ${oc.env:KBR_DATA_DIR,${paths.root_dir}/data}
log_dir: ${oc.env:KBR_LOG_DIR,${paths.root_dir}/outputs}
output_dir: ${hydra:runtime.output_dir}
