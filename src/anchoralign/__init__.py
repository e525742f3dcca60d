"""AnchorAlign: finetune VLA policies with Vision-Language Anchoring and Language-Action Alignment."""

__version__ = "0.1.0"
