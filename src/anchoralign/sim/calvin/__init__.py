"""calvin adapter (see env.py, protocol.py)."""
