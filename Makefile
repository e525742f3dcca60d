# Two commands do everything on a fresh machine: `make train` and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= osmesa
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: system venv train test test-slow test-slurm collect clean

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

test: venv
	$(PY) -m pytest -q

test-slow: venv
	$(PY) -m pytest -q -m slow

test-slurm: venv
	$(PY) -m pytest -q -m slurm

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache
