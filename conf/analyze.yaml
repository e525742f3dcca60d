# python analyze.py ckpt=PATH analysis=diagnostic|cka|probes [data=tabletop] [device=cpu]
# ckpt: a Lightning .ckpt or an exported policy folder; several side by side as a mapping:
#   python analyze.py analysis=cka 'ckpt={bc: RUN_A/checkpoints/last.ckpt, anchor_align: RUN_B/checkpoints/last.ckpt}'
# Results (results.json, results.md, PNG plots, tb/) go to the run directory below.
defaults:
  - analysis: diagnostic
  - data: null          # null: the dataset the (first) checkpoint was trained on
  - _self_

ckpt: ???
device: cpu
seed: 0
torch_threads: null     # e.g. 1 on a shared laptop
tensorboard: true

hydra:
  run:
    dir: outputs/analyze/${hydra:runtime.choices.analysis}/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
