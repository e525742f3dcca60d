# OFT-style parallel decoding (StarVLA's QwenOFT): the last K action queries' final states -> MLP-ResNet -> 7, L1.
_target_: anchoralign.models.heads.OFTMLPHead
_partial_: true
chunk_size: 8
action_dim: 7
hidden_dim: null          # null = 2 x backbone hidden size (StarVLA)
num_blocks: 2
use_proprio: true
