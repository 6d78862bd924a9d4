# lerobot-ilsrd: `make install | test | demo | bench`. Each bootstraps .venv if it is missing.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
# A working Python 3.12: `python3.12` on PATH, else a pyenv-installed 3.12.
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { echo $$p; break; }; done)
export HF_HUB_OFFLINE ?= 1
export MPLBACKEND ?= Agg

.PHONY: install test demo demo-robust demo-seeds bench

$(VENV)/.installed: pyproject.toml
	@test -n "$(PYTHON312)" || { echo "error: Python 3.12 not found (set PYTHON312=/path/to/python3.12)"; exit 1; }
	test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test,viz,ray]"
	touch $@

install: $(VENV)/.installed

test: install
	$(PY) -m pytest -q tests

demo: install
	$(PY) -m lerobot_ilsrd.workflows.demo

# The robust recipe end to end (chosen on validation seeds): randomised plants, the privileged MPC
# labelling 0.3 m beyond the keep-out sphere near the port's axis and 1.0 m on the chief's flank, no DART.
demo-robust: install
	$(PY) -m lerobot_ilsrd.workflows.demo --output-dir outputs/demo-robust --randomize wide \
		--expert mpc_privileged --dart-sigma 0 --expert-keep-out-margin 0.3 --expert-keep-out-flank-margin 1.0

# The demo once per training seed (1000, 2000, 3000), then outputs/demo_seeds/summary.md.
demo-seeds: install
	$(PY) -m lerobot_ilsrd.workflows.reproduce

bench: install
	$(PY) -m lerobot_ilsrd.workflows.perf
