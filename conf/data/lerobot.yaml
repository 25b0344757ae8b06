# A recorded LeRobotDataset v3.0 in a local folder (no hub, no network): the camera's video decoded
# once, resized and cached, with the dataset's action column. Splits are whole episodes.
#   python -m bench model=afa data=lerobot data.root=DIR data.camera=observation.images.top
# Recorded data has no counterfactual futures: the cf metrics are absent, not faked.
_target_: data.lerobot.LeRobotDataModule
root: null                # the dataset's folder (holding meta/info.json)
camera: null              # a video feature, e.g. observation.images.top; null: the dataset's only camera
action_key: action        # the action feature (a float vector); e.g. observation.state for a state-as-action world
action_norm: mean_std     # mean_std: (a - mean) / std by the dataset's meta/stats.json; none: as recorded
height: 32                # frames resized to height x width (area averaging)
width: 32
channels: 3               # 3: RGB; 1: grey (ITU-R 601 luma); the models' input channels follow it
seq_len: 10               # frames per window T
frame_stride: 1           # recorded frames between a window's frames; a step's action is the k recorded ones concatenated
stride: 5                 # a window starts every `stride` of its steps (windows overlap; none crosses an episode's end)
batch_size: 8
split: auto               # auto: the dataset's own train/val/test (meta/info.json splits) if it has all three, else seeded
split_fractions: {train: 0.8, val: 0.1, test: 0.1}   # seeded split: shares of the episodes (each split gets at least 1)
cache_dir: .cache/bench   # decoded frames, keyed by the folder's content and the settings above that change them
seed: ${seed}
loader_workers: 0
