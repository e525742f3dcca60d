# VLA-Adapter's Bridge Attention regression head, Pro form (L1). Width = the VLM's hidden size
# unless hidden_dim is set; one block per decoder layer.
_target_: anchoralign.models.heads.BridgeAttentionHead
_partial_: true           # the policy adds vlm_dim and num_layers from the backbone
chunk_size: 8             # K; must equal data.chunk_size
action_dim: 7
hidden_dim: null          # null = backbone hidden size (VLA-Adapter)
num_heads: 4              # VLA-Adapter: 8 heads of 112 on d=896
