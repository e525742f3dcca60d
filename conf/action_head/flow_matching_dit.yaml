# GR00T-style flow-matching DiT (StarVLA's QwenGR00T): cross-attention to the VLM tokens,
# AdaLN on the timestep, t = 0.999(1-u), u ~ Beta(1.5, 1), L2 on the velocity, 4 Euler steps.
# GR00T's DiT-B is 768 wide with 16 blocks; the tiny default is scaled to the tiny VLM (d=128).
_target_: anchoralign.models.heads.FlowMatchingDiTHead
_partial_: true
chunk_size: 8
action_dim: 7
hidden_dim: 128
num_layers: 4             # even blocks cross-attend, odd blocks self-attend
num_heads: 4
num_future_tokens: 8      # GR00T: 32
dropout: 0.0              # GR00T: 0.2 (at 100k steps; a short CPU run does not need it)
repeated_diffusion_steps: 4   # StarVLA: 8 (VLM features tiled R times)
num_inference_steps: 4
beta_alpha: 1.5
beta_beta: 1.0
