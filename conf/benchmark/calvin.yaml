# CALVIN ABC->D (docs/design.md §7.4): 1000 chains of 5 subtasks, 360 steps each, SR@1..5 and
# average length (summary.chains). Needs the calvin packages and the task_ABC_D dataset.
name: calvin
description: CALVIN long-horizon chains on env D
env:
  _target_: anchoralign.sim.calvin.env.make_calvin_env
  dataset_path: null     # path to task_ABC_D (its validation/ folder is env D)
  num_sequences: 1000
suites: [D]
axes:
  clean: [0]
valid_axes: [clean]
requires: [calvin_agent, calvin_env]
install_hint: "git clone --recurse-submodules https://github.com/mees/calvin && cd calvin && sh install.sh"
episodes_per_cell: 1000
seed: 0
