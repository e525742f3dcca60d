# The policy around the backbone: anchoralign.models.policy.VLAPolicy (every key is a VLAPolicy
# argument). VLA-Adapter's layout: learned action queries appended to the prompt, the Bridge
# Attention head reading the raw VLM states.
#   python train.py policy.finetune=full policy.raw_features=vision_text
num_action_queries: 16  # appended learned queries (VLA-Adapter: 64 on Qwen2.5-0.5B)
finetune: lora          # lora | full | frozen; backbone.lora.enabled follows it (train.yaml: lora_for_finetune)
raw_features: vision    # raw VLM states the Bridge Attention reads: vision | vision_text
use_proprio: true
