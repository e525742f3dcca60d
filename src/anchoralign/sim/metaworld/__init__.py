"""metaworld adapter (see env.py, protocol.py)."""
