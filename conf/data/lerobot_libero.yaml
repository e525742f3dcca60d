# A LeRobot dataset of LIBERO demos (e.g. HuggingFaceVLA/libero, or a LIBERO set converted by LeRobot):
# LIBERO's feature names and its gripper (+1 closes), on top of data=lerobot.
#   python train.py data=lerobot_libero data.root=PATH
defaults:
  - lerobot
  - _self_

benchmark: libero          # evaluated in LIBERO after training (needs the libero package; eval_at_end=false without it)
source:
  cameras:
    front: observation.images.image        # the agent-view camera
    wrist: observation.images.wrist_image
  state_key: observation.state              # eef pos 3 + axis-angle 3 + finger qpos 2: already ours
  action_key: action
  gripper_convention: "1_-1"                # LIBERO raw: +1 closes, -1 opens -> ours (a + 1) / 2
