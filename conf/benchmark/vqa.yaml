# python eval.py benchmark=vqa [ckpt=PATH]: exact-match VQA accuracy of a backbone on the held-out split
# (the shipped tiny VLM when ckpt is unset; a backbone folder or a finetuned policy's backbone otherwise).
name: vqa
runner: anchoralign.evaluation.vqa.run_vqa_benchmark
corpus_dir: data/vqa
split: heldout
batch_size: 64
max_items: null
