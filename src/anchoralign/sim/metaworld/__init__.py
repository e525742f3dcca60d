"""Meta-World adapter: the MT tasks in the project's conventions (env.py), their instructions (tasks.py),
the scene perturbation axes (perturbations.py). Demo collection writes a dataset, so it lives on the
data floor: `anchoralign.data.collect.collect_metaworld_demos` (`python collect.py benchmark=metaworld`)."""
