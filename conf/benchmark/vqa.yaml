# python eval.py benchmark=vqa [ckpt=PATH]: exact-match VQA accuracy of a backbone on the held-out split
# (the shipped tiny VLM when ckpt is unset; a backbone folder or a finetuned policy's backbone otherwise).
name: vqa
runner: anchoralign.evaluation.vqa.run_vqa_benchmark
corpus_dir: data/vqa        # the pretraining corpus (its held-out scenes), or any `collect.py kind=vqa` folder
generate_scenes: 400        # a missing corpus_dir is rendered first: this many scenes, half of them held out,
generate_seed: 1            # from a seed pretraining does not use (pretrain.corpus_seed: 0),
generate_image_size: 128    # at the tiny VLM's input size
split: heldout
batch_size: 64
max_items: null
