_target_: kbr.callbacks.make_wandb_logger
project: kbr
group: ${group}
name: ${variant}-${pad3:${seed}}
save_dir: ${paths.output_dir}
log_model: false
