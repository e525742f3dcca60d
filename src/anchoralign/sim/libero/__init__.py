"""libero adapter (see env.py, protocol.py)."""
