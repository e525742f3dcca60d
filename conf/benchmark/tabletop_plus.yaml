# LIBERO-Plus's seven axes at levels 1-5 (docs/design.md §7.3, §7.6); per-axis and pooled success.
defaults:
  - tabletop
  - _self_
name: tabletop_plus
description: LIBERO-Plus axes (camera, robot init, language, light, background, noise, layout) at levels 1-5
axes:
  clean: [0]
  camera: [1, 2, 3, 4, 5]
  robot_init: [1, 2, 3, 4, 5]
  language_rewrite: [1, 2, 3, 4, 5]
  lighting: [1, 2, 3, 4, 5]
  background: [1, 2, 3, 4, 5]
  sensor_noise: [1, 2, 3, 4, 5]
  layout: [1, 2, 3, 4, 5]
axis_options:
  layout: {mode: mixed}
episodes_per_cell: 10
