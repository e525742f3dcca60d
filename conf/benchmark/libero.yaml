# LIBERO (docs/design.md §7.1): 50 fixed init states per task, 10 settle steps, suite horizons
# 220/280/300/520, 256² renders rotated 180°, env.seed(7). Needs the libero package and assets.
name: libero
description: LIBERO suites, the OpenVLA/openpi evaluation loop
env:
  _target_: anchoralign.sim.libero.env.make_libero_env
  family: libero
  image_size: 224
  env_seed: 7
suites: [libero_spatial, libero_object, libero_goal, libero_10]
axes:
  clean: [0]
valid_axes: [clean]
requires: [libero.libero]
install_hint: "git clone https://github.com/Lifelong-Robot-Learning/LIBERO && pip install -e LIBERO (plus its assets)"
episodes_per_cell: 500   # 10 tasks x 50 init states per suite
seed: 7
