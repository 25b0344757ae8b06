# SLURM through hydra-submitit-launcher (`pip install -e '.[slurm]'`): one sbatch job per Hydra
# job, all reporting to one MLflow server:
#   python -m bench -m tracking=server model.num_gu=1,2,4,8 seed=0,1,2 hydra/launcher=slurm \
#     hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=1 trainer.accelerator=gpu
# Resources are keys of this file (hydra.launcher.KEY=value); every key of submitit's SlurmQueueConf
# is accepted, unknown keys are refused when the config is composed. Jobs inherit the launching
# shell's environment (sbatch --export=ALL), so MLFLOW_TRACKING_URI and the credentials are set
# there, never here.
defaults:
  - submitit_slurm
  - _self_

timeout_min: 60          # wall-clock limit per job
nodes: 1
tasks_per_node: 1        # N with trainer.strategy=ddp trainer.devices=N: one run trained by N tasks (docs/clusters.md)
cpus_per_task: 4         # torch threads follow it (OMP_NUM_THREADS in setup); `threads=N` overrides
mem_gb: 8
gpus_per_node: 0         # set 1 together with trainer.accelerator=gpu
partition: null          # your cluster's partition / account / qos, if it needs them
account: null
qos: null
constraint: null         # e.g. a GPU type
array_parallelism: 64    # at most this many jobs of one sweep run at once
max_num_timeout: 0       # resubmissions after a timeout: a resubmitted job resumes from its checkpoint
setup:                   # shell lines run before each job (e.g. "module load cuda", "source .venv/bin/activate")
  - 'export OMP_NUM_THREADS=$((SLURM_CPUS_PER_TASK > 0 ? SLURM_CPUS_PER_TASK : 1))'   # torch uses the cores it was given, not the whole node
additional_parameters: {}   # any other sbatch option, e.g. {mail-type: END}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j   # sbatch scripts and per-job stdout/stderr
