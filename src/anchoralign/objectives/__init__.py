"""Loss terms and their labels: L_action (per head), L_anchor, L_align, direction labels, ablation tables."""

from anchoralign.objectives.ablations import ABLATIONS, SCATTER_MAP, SHUFFLE_MAP, target_token_ids, target_words
from anchoralign.objectives.action import action_loss
from anchoralign.objectives.align import AlignObjective, AlignResult
from anchoralign.objectives.anchor import AnchorResult, AnchorTeacher, anchor_loss
from anchoralign.objectives.labels import DIRECTION_WORDS, IGNORE_INDEX, direction_labels

__all__ = [
    "ABLATIONS", "SCATTER_MAP", "SHUFFLE_MAP", "target_token_ids", "target_words", "action_loss", "AlignObjective",
    "AlignResult", "AnchorResult", "AnchorTeacher", "anchor_loss", "DIRECTION_WORDS", "IGNORE_INDEX", "direction_labels",
]
