# The policy around the backbone: anchoralign.models.policy.VLAPolicy (every key is a VLAPolicy
# argument). VLA-Adapter's layout: learned action queries appended to the prompt, the Bridge
# Attention head reading the raw VLM states.
#   python train.py policy.finetune=full policy.raw_features=vision_text
num_action_queries: 16  # appended learned queries (VLA-Adapter: 64 on Qwen2.5-0.5B)
finetune: lora          # lora | full | frozen; backbone.lora.enabled follows it (train.yaml: lora_for_finetune)
raw_features: vision    # raw VLM states the Bridge Attention reads: vision | vision_text
use_proprio: true
# The target locator (models/grounding.py): where the instructed object and the plate are, learnt
# from rendered tabletop scenes in the head warm-up (callbacks.head_warmup.locator_*) and read by the
# head beside the proprio. It reads stop-gradient states, so no arm's backbone trains through it.
# Tabletop worlds only: `policy.locator=null` for data of another world (LIBERO, your own).
locator:
  token_layer: 0        # the first decoder layer's vision states (the last layer's pointed 3-4x worse; [0, 1] side by side
                        # needs more scenes: 2.40 cm from 7,200, 11.7 cm from 2,700, where layer 0 gives 2.54 / ~2.5)
  width: 64
  camera: 0             # point at the front camera's tokens (fixed to the table); null: every camera's
  read_at: first        # read on the episode's first observation and kept (mid-episode the arm hides the target); every
  token_positions: true      # a learnt x/y per token slot added to each token's predicted position: held out
                             # 1.26 cm where without it 2.34 (Prismatic-family backbones only)
  # the wrist refinement (models/grounding.py): near its first answer, at hover height, the target's offset
  # from the gripper is read in the wrist camera's tokens and replaces the answer's target x/y; null: off
  refine_camera: 1           # the wrist camera
  refine_radius: 0.06        # m (x/y) from the first answer
  refine_height: [0.07, 0.14]  # m above the table top (the expert hovers at 0.11)
  relative: true             # the head also reads the target's and the plate's x/y minus the gripper's:
                             # 60 -> 70/100 at benchmark seed 1, 50 -> 60/100 at seed 2 (experiments/README.md)
