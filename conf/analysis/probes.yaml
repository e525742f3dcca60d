# Ridge probes per layer (appendices "Action Decodability" and "Direction Understanding").
#   python analyze.py analysis=probes ckpt=PATH
_target_: anchoralign.analysis.probes.run
_recursive_: false
name: probes
ckpt: ${ckpt}
device: ${device}
data: ${oc.select:data,null}
seed: ${seed}
episodes: all
max_episodes: 40
frames_per_episode: 16
batch_size: 16
bins: 256                # discretised action targets, per dimension over [-1, 1]
tau: 0.15                # direction labels of the chunk (the alignment labeler); stationary chunks dropped
ood_frac: 0.25           # share of instructions held out entirely for the direction probe's OOD split
include_pretrained: true # also probe the pretrained VLM (the frozen reference)
