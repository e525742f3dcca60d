# Any LeRobot v3.0 (or v2.1) dataset on disk, read with pyarrow + PyAV.
#   python train.py data=lerobot data.root=PATH
#   python train.py data=lerobot_libero data.root=PATH   # LIBERO's feature names and gripper (conf/data/lerobot_libero.yaml)
# Standard feature names by default; map yours with data.source.cameras.front=<key> etc.
# Non-7-D actions need data.source.action_indices=[...] (7 indices into the dataset's action);
# gripper encodings other than ours (1 = closed, 0 = open) need data.source.gripper_convention
# ("1_-1": LIBERO raw, +1 closes; "-1_1"; "0_1").
_target_: anchoralign.data.datamodule.AnchorAlignDataModule
benchmark: null            # no known world recorded it: no evaluation after training (set eval.benchmark=NAME to evaluate)
root: ???
source:
  _target_: anchoralign.data.lerobot.reader.LeRobotSource
  _partial_: true
  cameras:                 # project camera -> LeRobot video key (front first; drop wrist if absent)
    front: observation.images.front
    wrist: observation.images.wrist
  state_key: observation.state
  action_key: action
  action_indices: null
  state_indices: null
  gripper_convention: "1_0"
  tolerance_s: 1.0e-4
  video_cache_mb: 512      # per process; whole episodes are cached when the dataset fits
chunk_size: ${oc.select:action_head.chunk_size,8}  # K: follows the action head
batch_size: 32
num_workers: 2
val_num_workers: 1
val_fraction: 0.05
seed: ${oc.select:seed,0}  # follows the run's seed (shuffling)
split_seed: ${oc.select:warmup_seed,${oc.select:seed,0}}  # the train/val split: the warm-up reads it (train.yaml)
image_size: 64             # resize to the backbone's input size
norm_stats: compute
augment:
  _target_: anchoralign.data.transforms.ImageAugment
  crop_area: 0.9
  brightness: 0.2
  contrast: [0.8, 1.2]
  saturation: [0.8, 1.2]
  hue: 0.05
collect: null
