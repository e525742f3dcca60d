# LIBERO-PRO (docs/design.md §7.2): each axis is a regenerated suite <suite>_<suffix>; Total = mean of
# the 20 suite x axis cells (summary.mean_over_cells).
name: libero_pro
description: LIBERO-PRO object / swap / language / task / environment suites
env:
  _target_: anchoralign.sim.libero.env.make_libero_env
  family: libero_pro
  image_size: 224
  env_seed: 7
suites: [libero_spatial, libero_object, libero_goal, libero_10]
axes:
  clean: [0]
  object_swap: [1]
  position_swap: [1]
  language_rephrase: [1]
  task: [1]
  environment: [1]
valid_axes: [clean, object_swap, position_swap, language_rephrase, task, environment]
requires: [libero.libero]
install_hint: "git clone https://github.com/Zxy-MLlab/LIBERO-PRO && pip install -e LIBERO-PRO, then run its perturbation.py"
episodes_per_cell: 500
seed: 7
