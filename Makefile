# lerobot-ilsrd: `make install | test | demo | bench`. Each bootstraps .venv if it is missing.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
# A working Python 3.12: `python3.12` on PATH, else a pyenv-installed 3.12.
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { echo $$p; break; }; done)
export HF_HUB_OFFLINE ?= 1
export MPLBACKEND ?= Agg

.PHONY: install test demo demo-robust demo-authority demo-nominal demo-seeds bench

$(VENV)/.installed: pyproject.toml
	@test -n "$(PYTHON312)" || { echo "error: Python 3.12 not found (set PYTHON312=/path/to/python3.12)"; exit 1; }
	test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# No pip cache: torch's CUDA wheels are ~3.5 GB, and a cached copy beside the installed one has run CI out of disk.
	$(PY) -m pip install -q --no-cache-dir -e ".[test,viz,ray]"
	touch $@

install: $(VENV)/.installed

test: install
	$(PY) -m pytest -q -n auto --maxprocesses 4 --dist loadfile tests

demo: install
	$(PY) -m lerobot_ilsrd.workflows.demo

# The robust recipe with two near-chief DAgger rounds (2026-12-24): no nominal collision on 400 test starts,
# but over make demo's 30-minute budget (34.4 min here), so a command of its own.
demo-robust: install
	$(PY) -m lerobot_ilsrd.workflows.demo --near-chief-rounds 2 --output-dir outputs/demo-robust

# The robust recipe with an authority-reading student (50 steps), DAgger on the `authority` plants, three
# near-chief rounds, then 2 DAgger + 1 near-chief round with noise to 10x, the authority estimate's prior
# weighed by the sensor noise (AN3E, 2026-12-24; see the README).
demo-authority: install
	$(PY) -m lerobot_ilsrd.workflows.demo --recipe authority --output-dir outputs/demo-authority

# The paper's setting, the demo's recipe until 2026-12-21: the MPC on the nominal plant, its own 0.1 m margin.
demo-nominal: install
	$(PY) -m lerobot_ilsrd.workflows.demo --recipe nominal --output-dir outputs/demo-nominal

# The demo once per training seed (1000, 2000, 3000), then outputs/demo_seeds/summary.md.
demo-seeds: install
	$(PY) -m lerobot_ilsrd.workflows.reproduce

bench: install
	$(PY) -m lerobot_ilsrd.workflows.perf
