# python collect.py [kind=demos|vqa] [n_episodes=300] [out=PATH] [seed=0] [overwrite=true]
# Demos: the scripted expert's successful episodes as a LeRobot v3.0 dataset (+ collect_summary.json).
# VQA: python collect.py kind=vqa n_scenes=2000 out=PATH  (the tiny VLM's pretraining corpus).
# Meta-World: python collect.py benchmark=metaworld n_episodes=50 out=PATH
# Unknown keys are rejected (Hydra struct mode); all input is checked before any simulation.
defaults:
  - benchmark: tabletop  # the world to collect in: tabletop (embedded) | metaworld (its scripted experts, demos only)
  - _self_

kind: demos
n_episodes: 300       # successful episodes to keep (demos); = data/tabletop.yaml's (see there why 300)
n_scenes: 2000        # scenes to render (vqa)
out: null             # null: <checkout>/data/tabletop (demos) or <checkout>/data/vqa (vqa)
seed: 0
image_size: 128       # the embedded world's frames (the tiny VLM sees 128 px)
overwrite: false      # true replaces a non-empty out
max_steps: 150        # episode step limit (demos)
max_tries: null       # demos: attempts before giving up; null = 2 * n_episodes + 10
heldout_fraction: 0.1 # vqa: share of scenes in the held-out split
workers: 2            # demos: expert processes (the parent encodes and writes); vqa: rendering processes; same data for any count
aim_noise: 0.0        # demos: the expert first hovers off the target by N(0, this) m per axis, then corrects
dart_noise: 0.0       # demos: DART, the approach and descent executed with noise of this std (m per step), labels the expert's
regrasp_fraction: 0.0 # demos: this share of episodes starts after a planned miss beside the target (the expert reopens, retries)
codec: av1            # av1 (libsvtav1, LeRobot's default) | h264 (libx264)
crf: 20               # video quality (lower = better); LeRobot's default is 30
progress: true

hydra:
  run:
    dir: outputs/collect/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
