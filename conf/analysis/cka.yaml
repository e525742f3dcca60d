# Text-token linear CKA per decoder layer vs the pretrained VLM (appendix "Representation Analysis").
#   python analyze.py analysis=cka ckpt=PATH
_target_: anchoralign.analysis.cka.run
_recursive_: false
name: cka
ckpt: ${ckpt}
device: ${device}
data: ${oc.select:data,null}
seed: ${seed}
episodes: all
max_episodes: 20
frames_per_episode: 8    # a fixed, seeded evaluation set of dataset frames
batch_size: 16
pool: mean               # mean: one row per sample (X in R^{n x d}) | tokens: one row per text token
random_baseline: true    # also report CKA of a random-init copy vs the pretrained VLM (the floor)
