# The embedded world's standard suite: clean scenes of the training distribution.
name: tabletop
description: clean pick-and-place scenes from the demo distribution
env:
  _target_: anchoralign.sim.perturbations.tabletop.make_tabletop_env
  image_size: 128         # the tiny VLM sees 128 px (its towers; README "The tiny VLM")
  max_steps: 200          # policy steps; the expert needs <= 150
  split: train
  n_objects: [3, 4]
  n_plates: 1
suites: [pick_place]
axes:
  clean: [0]
episodes_per_cell: 100   # the main job's figure: 100 episodes (a 50-episode rate is +-7 points at 80 %)
# Seeds 0-4 were looked at while the default recipe was chosen (experiments/README.md): the main job
# reports seed 5, which no choice used. Compare candidate recipes at eval.seed=1..4, never at 5.
seed: 5
