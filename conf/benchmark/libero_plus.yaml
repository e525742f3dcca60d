# LIBERO-Plus (docs/design.md §7.3): variants tagged by category and difficulty in
# task_classification.json, 1 episode per variant from initial_states[0]; Total = pooled success.
# episodes_per_cell caps the variants run per cell (the full set is 10,030 variants).
name: libero_plus
description: LIBERO-Plus seven categories at difficulty 1-5
env:
  _target_: anchoralign.sim.libero.env.make_libero_env
  family: libero_plus
  image_size: 224
  env_seed: 7
suites: [libero_spatial, libero_object, libero_goal, libero_10]
axes:
  clean: [0]
  camera: [1, 2, 3, 4, 5]
  robot_init: [1, 2, 3, 4, 5]
  language_rewrite: [1, 2, 3, 4, 5]
  lighting: [1, 2, 3, 4, 5]
  background: [1, 2, 3, 4, 5]
  sensor_noise: [1, 2, 3, 4, 5]
  layout: [1, 2, 3, 4, 5]
valid_axes: [clean, camera, robot_init, language_rewrite, lighting, background, sensor_noise, layout]
requires: [libero.libero]
install_hint: "git clone https://github.com/sylvestf/LIBERO-plus && pip install -e LIBERO-plus, and unpack its HF assets"
episodes_per_cell: 20
seed: 7
