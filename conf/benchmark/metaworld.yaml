# Meta-World v3 MT tasks (docs/design.md §7.5): one episode per training goal k (k < 50), success if
# info["success"] is 1 at any step; the corner cameras are rotated 180°. Perturbations: the generic
# camera/lighting/background/noise wrappers, and rand_vec/hand_init_pos versions of the scene axes.
name: metaworld
description: Meta-World MT tasks with the wrappers that apply
env:
  _target_: anchoralign.sim.metaworld.env.make_metaworld_env
  tasks: ${..suites}
  image_size: 64
  max_steps: 150        # the scripted experts finish in < 100 steps; the official horizon is 500
  camera: corner2
  wrist_camera: gripperPOV
suites: [reach-v3, push-v3, pick-place-v3, drawer-open-v3, button-press-topdown-v3]
axes:
  clean: [0]
  camera: [1, 3, 5]
  lighting: [1, 3, 5]
  background: [1, 3, 5]
  sensor_noise: [1, 3, 5]
  robot_init: [1, 3, 5]
  layout: [1, 3, 5]
  position_swap: [1]
  language_rephrase: [1, 3, 5]
valid_axes: [clean, camera, lighting, background, sensor_noise, robot_init, layout, position_swap, language_rephrase, language_rewrite]
requires: [metaworld]
install_hint: pip install metaworld==3.1.1
episodes_per_cell: 5
seed: 0
