# L = L_action + lambda_anchor * L_anchor + lambda_align * L_align  (paper's defaults)
lambda_anchor: 0.1
lambda_align: 0.02
tau: 0.15                 # stationarity threshold on ||mean chunk translation||, in label_space units
label_space: raw          # raw: the data's action units (zero motion stays 0) | normalized: the q01/q99 [-1, 1] targets
anchor_layers: all        # all decoder layers, or a list of indices
anchor_reduction: mean    # mean: element-wise MSE per layer (lambda 0.1 sensible) | sum: per-sample sum of squares
# teacher_towers: the anchor runs its own pretrained towers + projector on the images, as the paper's
# anchor "processes the same input batch (images, text)". student_embeds (the decoder alone, fed the
# student's embeddings) lets LoRA'd towers drift unseen: measured 500 steps, tiny VLM, held-out VQA
# 41% -> 2% and text-token CKA 0.15 (BC: 41%, 0.83); teacher_towers keeps 41%.
anchor_input: teacher_towers    # teacher_towers | student_embeds
