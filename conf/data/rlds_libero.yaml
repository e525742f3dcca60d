# OpenVLA's LIBERO RLDS sets (HF openvla/modified_libero_rlds: libero_{spatial,object,goal,10}_no_noops),
# read without TensorFlow (anchoralign.data.rlds).
#   python train.py data=rlds_libero data.root=/data/modified_libero_rlds/libero_spatial_no_noops/1.0.0
#   python train.py data=rlds_libero data.root=/data/modified_libero_rlds data.source.name=libero_10_no_noops
# The first setup makes one pass over the records (CRC-checked) and caches actions/states/lengths in
# $ANCHORALIGN_CACHE_DIR (default ~/.cache/anchoralign). Frames stay as stored (180° rotated vs. the sim;
# LIBERO evaluation rotates sim frames to match). For long runs, convert once and use data=lerobot:
#   python -m anchoralign.data.rlds.convert src=PATH out=PATH image_size=128
_target_: anchoralign.data.datamodule.AnchorAlignDataModule
benchmark: libero          # evaluated in LIBERO after training (needs the libero package; eval_at_end=false without it)
root: ???
source:
  _target_: anchoralign.data.rlds.reader.RLDSEpisodeSource
  _partial_: true          # called as source(root=...) in setup()
  name: null               # builder name when root is the data dir (e.g. libero_spatial_no_noops)
  version: null            # null: the highest version folder
  split: train
  cameras:                 # project camera -> RLDS image key (front first; drop wrist if absent)
    front: steps/observation/image
    wrist: steps/observation/wrist_image
  state_key: steps/observation/state     # eef pos 3 + axis-angle 3 + finger qpos 2: already ours
  action_key: steps/action
  instruction_key: steps/language_instruction
  action_indices: null     # 7 source indices when the action is not 7-D
  state_indices: null      # 8 source indices when the state is not 8-D
  gripper_convention: "1_-1"   # LIBERO raw: +1 closes, -1 opens -> ours (a + 1) / 2
  lowercase_instruction: true  # as OpenVLA's LIBERO transform
  fps: 20
  decode_size: ${..image_size}  # JPEG DCT-domain downscale towards the training size (~3.5x faster)
  cache_episodes: 8        # parsed episodes kept per worker
  cache_dir: null          # null: $ANCHORALIGN_CACHE_DIR or ~/.cache/anchoralign
  verify_crc: true
chunk_size: ${oc.select:action_head.chunk_size,8}  # K: follows the action head
batch_size: 32
num_workers: 2
val_num_workers: 1
val_fraction: 0.05         # OpenVLA holds out train[95%:]
seed: ${oc.select:seed,0}  # follows the run's seed (shuffling)
split_seed: ${oc.select:warmup_seed,${oc.select:seed,0}}  # the train/val split: the warm-up reads it (train.yaml)
image_size: 64             # LIBERO frames are 256 px; resize to the backbone's input size
norm_stats: compute        # q01/q99 over the whole set (stats_json is LeRobot only)
augment:
  _target_: anchoralign.data.transforms.ImageAugment
  crop_area: 0.9
  brightness: 0.2
  contrast: [0.8, 1.2]
  saturation: [0.8, 1.2]
  hue: 0.05
collect: null
