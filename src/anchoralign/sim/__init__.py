"""Simulated worlds: the embedded tabletop (`sim.tabletop`), perturbation wrappers and adapters."""
