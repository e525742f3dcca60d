# L = L_action + lambda_anchor * L_anchor + lambda_align * L_align  (paper's defaults)
lambda_anchor: 0.1
lambda_align: 0.02
tau: 0.15                 # stationarity threshold on ||mean chunk translation||, in label_space units
label_space: raw          # raw: the data's action units (zero motion stays 0) | normalized: the q01/q99 [-1, 1] targets
anchor_layers: all        # all decoder layers, or a list of indices
anchor_reduction: mean    # mean: element-wise MSE per layer (lambda 0.1 sensible) | sum: per-sample sum of squares
anchor_input: student_embeds   # student_embeds (paper's decoder-only anchor) | teacher_towers
