"""Test fixtures shipped with the package: synthetic LeRobot datasets (`lerobot`) and a tiny
LIBERO-like RLDS builder (`rlds`), used by the tests and the loader benchmarks. A leaf: no floor imports it."""
