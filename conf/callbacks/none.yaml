# No callbacks (no checkpoints): quick experiments.
