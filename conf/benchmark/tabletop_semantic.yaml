# The paper's real-robot tests on the embedded world: a held-out target colour/shape ("pink mug")
# and clutter.
defaults:
  - tabletop
  - _self_
name: tabletop_semantic
description: held-out target colour/shape and clutter
axes:
  clean: [0]
  heldout_target: [1, 2, 3, 4, 5]
  clutter: [1, 2, 3, 4, 5]
episodes_per_cell: 10
