# Standard BC (VLA-Adapter): L = L_action. L_align is still measured (not trained) to show alignment.
defaults:
  - anchor_align
  - _self_
lambda_anchor: 0.0
lambda_align: 0.0
