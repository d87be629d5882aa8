backend: none
project: torchrl_cplan
exp_name: ${stage}
mode: auto            # wandb: auto (online only with an API key and a reachable server) | online | offline
log_dir: ${run_dir}/logs
log_every: 50         # gradient steps between logged metrics
progress: true        # tqdm progress bars
