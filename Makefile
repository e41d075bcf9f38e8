# atomlib — the two commands: `make repro` (regenerate every figure) and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
KERNEL := atomlib
STAMP := $(VENV)/.installed

.PHONY: test test-fast repro repro-ci metrics lock bench kernel clean-venv

# The environment: created from the exact lock when missing (or when the lock changed), atomlib installed into it.
$(STAMP): environment.lock pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r environment.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps -e .
	@touch $(STAMP)

# papermill runs notebooks with an explicitly named kernel; register it inside the venv.
kernel: $(STAMP)
	@$(BIN)/python -m ipykernel install --sys-prefix --name $(KERNEL) --display-name "atomlib (.venv)" >/dev/null

# The suite runs on TEST_WORKERS processes (pytest-xdist), whole test files to one worker so a file's
# module-level fixtures are built once; 2 is this project's machine (2 cores), `TEST_WORKERS=auto` uses every
# core, `TEST_WORKERS=0` runs in this one process.
TEST_WORKERS ?= 2
test: $(STAMP) kernel
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test-fast: $(STAMP) kernel
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow"

# Ends with where the reproduction report is and its summary line (how many claims agree / differ).
repro: $(STAMP) kernel
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc repro
	@echo "reproduction report: reports/reproduction.md (reports/reproduction.html with the figures)"
	@grep -m1 '^Claims:' reports/reproduction.md

# The reduced pipeline that CI runs: the same stages with base.budget=ci, in a temporary copy of the project
# (dvc exp run --temp), so params.yaml, dvc.lock and the full run's outputs stay as they were and a later
# `make repro` is the full run. Needs a git commit (a clone has one).
repro-ci: $(STAMP) kernel
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc exp run --temp --set-param base.budget=ci

# The committed metrics as read by dvc, one short table (metric, value) per file: dvc's own `dvc metrics show`
# prints one row per file with every key a column, as wide as all the keys. `dvc metrics diff` lists one row per
# number that changed (e.g. `dvc metrics diff HEAD~1`).
metrics: $(STAMP)
	@$(BIN)/dvc metrics show --json | $(BIN)/python -m atomlib.report tables

lock:
	$(BIN)/python -m pip install --quiet pip-tools
	$(BIN)/pip-compile --quiet --strip-extras --no-emit-find-links --no-emit-index-url \
	  --extra pipeline --extra planning --extra test --extra live --extra sweeps --extra browser --extra dev -o environment.lock pyproject.toml
	@# The CPU wheel on the build machine carries a local version (+cpu); the lock names the plain release so it
	@# installs everywhere (pip picks the local CPU wheel where it is on disk).
	sed -i -E 's/^torch==([0-9.]+)\+cpu/torch==\1/' environment.lock

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_sim.py

clean-venv:
	rm -rf $(VENV)
