"""Research probes outside the installed package (experiments/README.md): `python -m experiments.NAME`."""
