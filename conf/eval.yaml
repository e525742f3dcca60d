# python eval.py ckpt=PATH benchmark=NAME [episodes=N] [workers=W] [replan_every=k]
#        eval.py policy=ws://HOST:PORT benchmark=NAME   (a policy served by serve.py)
#   ckpt: a Lightning .ckpt, an exported policy folder (run dir's export/), or expert | random
#   benchmark: tabletop | tabletop_pro | tabletop_plus | tabletop_semantic | metaworld |
#              libero | libero_pro | libero_plus | calvin | vqa
defaults:
  - benchmark: tabletop
  - rollout@_here_: default   # conf/rollout/: episodes, workers, replan_every, max_steps, videos_per_cell, seed, progress
  - _self_

ckpt: ???
policy: null            # ws://HOST:PORT: a policy served by serve.py (replaces ckpt; any benchmark), or a path as ckpt
api_key: null           # for a server started with api_key=...
alignment: true         # ask the policy's language head the diagnostic question per chunk (if it has one)
start_method: spawn     # spawn | forkserver (workers > 1)
device: cpu
tensorboard: true
num_threads: 1          # torch intra-op threads of this process (= train.py's; rollout workers use 1 each). Two threads on
                        # 2 shared cores beside one busy process: 0.17 s per policy query where one took 0.05 s (measured)

hydra:
  run:
    dir: outputs/eval/${benchmark.name}/${now:%Y-%m-%d}_${now:%H-%M-%S}
  sweep:
    dir: multirun/eval/${now:%Y-%m-%d}_${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
