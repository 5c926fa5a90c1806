# @package hydra.launcher
# SLURM through the submitit launcher (pip install "bevmtl[slurm]"): each run of a multirun is
# one SLURM job; inside it Lightning reads the SLURM environment, so set one task per GPU and
# do not relaunch processes (trainer=ddp with devices and num_nodes set explicitly).
#   bevmtl-train -m hydra/launcher=slurm trainer=ddp trainer.devices=4 trainer.num_nodes=2 \
#       hydra.launcher.partition=gpu 'experiment=glob(ablation_*)'
defaults:
  - submitit_slurm
  - _self_
timeout_min: 720
nodes: ${trainer.num_nodes}
tasks_per_node: ${trainer.devices}
gpus_per_node: ${trainer.devices}
cpus_per_task: 8
mem_gb: 64
partition: null
array_parallelism: 16
setup: []
