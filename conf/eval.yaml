# python eval.py ckpt=PATH benchmark=NAME [episodes=N] [workers=W] [replan_every=k]
#        eval.py policy=ws://HOST:PORT benchmark=NAME   (a policy served by serve.py)
#   ckpt: a Lightning .ckpt, an exported policy folder (run dir's export/), or expert | random
#   benchmark: tabletop | tabletop_pro | tabletop_plus | tabletop_semantic | metaworld |
#              libero | libero_pro | libero_plus | calvin | vqa
defaults:
  - benchmark: tabletop
  - _self_

ckpt: ???
policy: null            # ws://HOST:PORT: a policy served by serve.py (replaces ckpt; any benchmark), or a path as ckpt
api_key: null           # for a server started with api_key=...
episodes: null          # episodes per cell; null = the benchmark's episodes_per_cell
workers: 1              # rollout processes (each builds its env and policy once)
replan_every: null      # null = execute each predicted chunk open-loop; k = re-query every k steps
max_steps: null         # null = the benchmark env's horizon
videos_per_cell: 2      # the first N episodes of every cell are saved as mp4 and to TensorBoard
seed: null              # null = the benchmark's seed (scenes are paired across cells)
alignment: true         # ask the policy's language head the diagnostic question per chunk (if it has one)
start_method: spawn     # spawn | forkserver (workers > 1)
device: cpu
tensorboard: true
progress: true

hydra:
  run:
    dir: outputs/eval/${benchmark.name}/${now:%Y-%m-%d}_${now:%H-%M-%S}
  sweep:
    dir: multirun/eval/${now:%Y-%m-%d}_${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
