# Set-up and the two commands of the README. Every target creates or reuses .venv idempotently:
# torch==2.13.0 first (a local CPU wheel here; a plain `torch` would pull a multi-GB CUDA build),
# then the project with its test extras, re-installed only when pyproject.toml changes.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.savla-installed
export HF_HUB_OFFLINE := 1
export MUJOCO_GL ?= egl

.PHONY: venv quickstart lint test test-fast bench clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

quickstart: venv
	$(VENV)/bin/savla quickstart

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# The suite runs in TEST_JOBS processes (pytest-xdist), one test file per process at a time so a
# file's module fixtures are built once; every test process uses one torch thread (conftest.py).
TEST_JOBS ?= 2

test: venv lint
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile --durations=15

test-fast: venv
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile -m "not slow"

clean-venv:
	rm -rf $(VENV)
