# LIBERO-PRO's axes on the embedded world (docs/design.md §7.2): paraphrased instructions,
# a recoloured/resized target still named as the original, the target swapped with another object.
defaults:
  - tabletop
  - _self_
name: tabletop_pro
description: LIBERO-PRO axes (language rephrase, object swap, position swap); score = mean over cells
axes:
  clean: [0]
  language_rephrase: [1, 3, 5]
  object_swap: [1, 3, 5]
  position_swap: [1, 3, 5]
episodes_per_cell: 20
