# An existing Ray cluster through hydra-ray-launcher (`pip install -e '.[ray]'`): every Hydra job is
# one Ray task on the cluster, reporting to one MLflow server:
#   RAY_ADDRESS=head.lab:6379 MLFLOW_TRACKING_URI=http://mlflow.lab:5000 \
#     python -m bench -m tracking=server model.num_gu=1,2,4,8 seed=0,1,2 hydra/launcher=ray
# Without RAY_ADDRESS, `auto` joins a cluster started on this machine (`ray start --head`).
# The code must be importable on the workers (the same checkout and .venv on every node, or a
# runtime_env under ray.init). Resources per job are keys of ray.remote.
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:   # keyword arguments of ray.init()
    address: ${oc.env:RAY_ADDRESS,auto}
    # hydra-ray-launcher 1.2.2 sets 75 MB here unless the key exists, and Ray refuses the key when it
    # joins an existing cluster (ValueError: object_store_memory must not be provided)
    object_store_memory: null
    runtime_env:
      # Ray's workers have the environment of `ray start` on their node, not the driver's: what a job
      # reads from its environment travels with it, resolved when the sweep starts (the tracking
      # server, its login, and the sweep the runs belong to). Ray keeps these in its job table.
      env_vars:
        MLFLOW_TRACKING_URI: ${tracking.uri}
        MLFLOW_TRACKING_USERNAME: ${oc.env:MLFLOW_TRACKING_USERNAME,""}
        MLFLOW_TRACKING_PASSWORD: ${oc.env:MLFLOW_TRACKING_PASSWORD,""}
        BENCH_SWEEP_ID: ${oc.env:BENCH_SWEEP_ID,""}
        BENCH_SWEEP_PARENT_RUN_ID: ${oc.env:BENCH_SWEEP_PARENT_RUN_ID,""}
  remote:   # keyword arguments of ray.remote() for each job
    num_cpus: 2
    num_gpus: 0   # set 1 together with trainer.accelerator=gpu
    max_calls: 1  # a fresh worker process per job (Ray's default for GPU tasks)
