# Two commands do everything on a fresh machine: `make train` and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= osmesa
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: system venv train test test-unit test-slow test-slurm check-install collect clean

# OSMesa renders MuJoCo offscreen on a CPU; ffmpeg is not needed (PyAV ships its codecs).
system:
	@if ! ldconfig -p | grep -q libOSMesa; then \
	  echo "installing libosmesa6 (offscreen rendering)"; \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq libosmesa6; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq libosmesa6; fi; \
	fi

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

venv: system $(STAMP)

train: venv
	$(PY) train.py

collect: venv
	$(PY) collect.py

# Every run prints its 15 slowest tests (--durations in pyproject.toml) and fails a test that hangs
# past 600 s (pytest-timeout; slow/slurm tests get an hour, tests/conftest.py).
test: venv
	$(PY) -m pytest -q

# the in-process unit tests only: no simulator, no subprocess, no DDP, no rollouts (about a minute)
test-unit: venv
	$(PY) -m pytest -q -m 'not slow and not slurm and not mujoco and not subprocess and not ddp and not rollout'

test-slow: venv
	$(PY) -m pytest -q -m slow

test-slurm: venv
	$(PY) -m pytest -q -m slurm

# a fresh venv, `pip install .` (non-editable) of the committed tree, then export / serve / evaluate
# from outside the repository (.ci/check_install.sh; minutes, mostly the install)
check-install:
	.ci/check_install.sh

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache
