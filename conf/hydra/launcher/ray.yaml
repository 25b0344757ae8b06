# An existing Ray cluster through hydra-ray-launcher (`pip install -e '.[ray]'`): every Hydra job is
# one Ray task on the cluster, reporting to one MLflow server:
#   RAY_ADDRESS=ray://head.lab:10001 MLFLOW_TRACKING_URI=http://mlflow.lab:5000 \
#     python -m bench -m tracking=server model.num_gu=1,2,4,8 seed=0,1,2 hydra/launcher=ray
# Without RAY_ADDRESS, `auto` joins a cluster started on this machine (`ray start --head`).
# The code must be importable on the workers (the same checkout and .venv on every node, or a
# runtime_env under ray.init). Resources per job are keys of ray.remote.
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:   # keyword arguments of ray.init()
    address: ${oc.env:RAY_ADDRESS,auto}
  remote:   # keyword arguments of ray.remote() for each job
    num_cpus: 2
    num_gpus: 0   # set 1 together with trainer.accelerator=gpu
    max_calls: 1  # a fresh worker process per job (Ray's default for GPU tasks)
