# Two commands do everything on a fresh machine: `make train` and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= osmesa
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: system venv train paper test test-unit test-slow test-slurm check-install collect clean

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

# The paper grid on this machine, then its report (docs/paper_grid.md). COPIES copies of the sweep share
# its jobs: each skips a job another copy runs, and one collects the demos and computes the shared head
# warm-up while the others wait for them (anchoralign/holds.py). The first copy prints to the terminal, the
# others to outputs/paper/GRID.copyN.log. Run it again to finish what is missing.
COPIES ?= 2
GRID ?= grid
# one copy of the grid, rolling out on 1 worker
PAPER_COPY = $(PY) train.py -m +sweep=paper grid_name=$(GRID) after_train.paper.workers=1
paper: venv
	@mkdir -p outputs/paper; pids=""; \
	for i in $$(seq 2 $(COPIES)); do \
	  $(PAPER_COPY) > outputs/paper/$(GRID).copy$$i.log 2>&1 & \
	  pids="$$pids $$!"; \
	done; \
	trap 'kill $$pids 2>/dev/null; exit 130' INT TERM; \
	rc=0; $(PAPER_COPY) || rc=1; \
	for p in $$pids; do wait $$p || rc=1; done; \
	if [ $$rc != 0 ]; then echo "make paper: a copy of the grid failed (its output or outputs/paper/$(GRID).copy*.log say why); make paper again finishes what is missing" >&2; exit 1; fi
	$(PY) analyze.py analysis=report dir=outputs/paper/$(GRID)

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
