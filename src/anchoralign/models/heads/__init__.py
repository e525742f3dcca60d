"""Action heads: Bridge Attention (VLA-Adapter Pro), GR00T flow-matching DiT, OFT MLP."""

from anchoralign.models.heads.base import ActionHead, HeadContext, HeadLoss
from anchoralign.models.heads.bridge_attention import BridgeAttentionHead
from anchoralign.models.heads.flow_matching_dit import FlowMatchingDiTHead
from anchoralign.models.heads.oft_mlp import OFTMLPHead

HEADS = {
    "bridge_attention": BridgeAttentionHead,
    "flow_matching_dit": FlowMatchingDiTHead,
    "oft_mlp": OFTMLPHead,
}

__all__ = ["ActionHead", "HeadContext", "HeadLoss", "BridgeAttentionHead", "FlowMatchingDiTHead", "OFTMLPHead", "HEADS"]
