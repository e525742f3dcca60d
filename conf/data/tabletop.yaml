# The embedded tabletop demos (the default). `prepare_data()` collects them into `root`
# (`python collect.py` with `collect:` below) when no dataset is there yet.
#   python train.py data=tabletop [data.root=PATH]
_target_: anchoralign.data.datamodule.AnchorAlignDataModule
benchmark: tabletop       # the world this data comes from: train.py evaluates there after training (eval.benchmark)
root: ${oc.select:paths.data_dir,data}/tabletop   # <launch dir>/data/tabletop (git-ignored)
source:
  _target_: anchoralign.data.lerobot.reader.LeRobotSource
  _partial_: true          # called as source(root=...) in setup()
  cameras:
    front: observation.images.front
    wrist: observation.images.wrist
  state_key: observation.state
  action_key: action
chunk_size: ${oc.select:action_head.chunk_size,8}  # K: follows the action head
batch_size: 16             # a LoRA step with the anchor's teacher: ~1 s at 16 on one core
num_workers: 2             # 2 cores: two persistent workers decode + augment
val_num_workers: 1
val_fraction: 0.1          # split by episode, seeded
seed: ${oc.select:seed,0}  # follows the run's seed (shuffling)
split_seed: ${oc.select:warmup_seed,${oc.select:seed,0}}  # the train/val split: the warm-up reads it (train.yaml)
image_size: null           # null keeps the dataset's (128 as collected)
norm_stats: compute        # compute | stats_json | PATH to a NormStats JSON
augment:                   # VLA-Adapter's, less its random crop; train split only. `data.augment=null` disables.
  _target_: anchoralign.data.transforms.ImageAugment
  # No random crop here (VLA-Adapter: 0.9): a crop shifts where the table appears in the frame, by up
  # to ~3 cm at 128 px, and the policy's target locator (policy.locator) reads table positions from
  # where things appear, as it learnt them on whole frames (experiments/README.md, "grounding_probe":
  # warmed on centre crops, the frozen arm succeeded 7/30; the same warm-up + 300 LoRA steps on
  # random crops, 2/30 at the same seeds).
  crop_area: 1.0
  brightness: 0.2
  contrast: [0.8, 1.2]
  saturation: [0.8, 1.2]
  hue: 0.05
collect:                   # used only when root holds no dataset (one collected with another seed,
                           # image_size or aim_noise is refused, with what to do)
  # BC with the true object positions reaches 76 % on `tabletop` from 50 demos, 90 % from 100
  # (python -m experiments.privileged_bc): 50 would cap any policy below the 80 % target. The default
  # recipe from 200: 84/100 at benchmark seed 1 where 100 gave 70/100 (chosen there), 70/100 at seed 2
  # where 100 gave 60/100 (experiments/README.md, "grasp_trace"); from 300: 90 and 79/100 at benchmark
  # seeds 1 and 2 where 200 gave 73 and 61/100 on the deterministic demos (chosen there; "300 demos")
  n_episodes: 300
  seed: 0
  image_size: 128          # = the tiny VLM's input size
  workers: 2               # expert processes
  # > 0: the expert first hovers off the target by N(0, aim_noise) m per axis, then corrects there
  # (demos of the correction a policy off by its locator's error needs). 0.02 with the default
  # recipe: 14/50 and 21/100 at benchmark seeds 0 and 1, where clean demos gave 13/50 and 32/100
  aim_noise: 0.0
  # > 0: DART, the expert's approach and descent executed with correlated noise of this std (m per step)
  # and labelled with the expert's own correcting action (data/collect.py); 0: the expert's actions
  dart_noise: 0.0
  # > 0: this share of the demos starts just after the expert closed beside the target on purpose, and
  # shows it reopening and going back (data/collect.py, "Re-grasp demos"); the miss itself is not recorded
  regrasp_fraction: 0.0
