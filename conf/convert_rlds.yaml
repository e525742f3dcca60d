# RLDS (TFDS builder dir) -> LeRobot v3.0, in the project conventions.
#   python -m anchoralign.data.rlds.convert src=PATH out=PATH [image_size=128] [max_episodes=N]
# src: the builder dir (<data_dir>/<name>/<version>/), or <data_dir> with name=..., version optional.
defaults:
  - _self_
  - override hydra/hydra_logging: disabled
  - override hydra/job_logging: stdout

src: ???
out: ???
name: null
version: null
split: train
image_size: null      # null keeps the stored size (LIBERO: 256); e.g. 128 or 224 to shrink
codec: av1            # av1 (libsvtav1) | h264 (libx264)
crf: 20
max_episodes: null
robot_type: panda
overwrite: false
# Key map / conventions of the source (RLDSEpisodeSource kwargs); the defaults are OpenVLA's LIBERO sets.
source:
  cameras:
    front: steps/observation/image
    wrist: steps/observation/wrist_image
  state_key: steps/observation/state
  action_key: steps/action
  instruction_key: steps/language_instruction
  gripper_convention: "1_-1"   # LIBERO raw: +1 closes, -1 opens
  lowercase_instruction: true

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
