# The VQA retention curve after the fact: every periodic checkpoint of each run, scored on the
# held-out VQA split (the scorer of `eval.py benchmark=vqa`), with the pretrained VLM at step 0.
#   python analyze.py analysis=vqa_retention 'ckpt={bc_baseline: RUN_A, anchor_align: RUN_B}'
# (During training the same curve comes from the VQARetention callback: val/vqa_accuracy.)
_target_: anchoralign.analysis.vqa_retention.run
_recursive_: false
name: vqa_retention
ckpt: ${ckpt}
device: ${device}
corpus: data/vqa
split: heldout
max_items: 300
batch_size: 64
include_pretrained: true
