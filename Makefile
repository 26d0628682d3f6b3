# Two commands on a fresh machine:  `make quickstart`  and  `make test`.
# While coding: `make test-fast` (the tests not marked slow, a few minutes).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install quickstart test test-fast lint format

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# constraints.txt pins one working set inside pyproject's ranges, so that CI installs the same
# versions every time; `pip install -e ".[dev]"` alone takes any versions inside the ranges.
install: $(BIN)/python
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev]"

# A short training run (SAC and SAC+STA on Hopper, CPU-sized) and a relay evaluation between the
# agents; results under runs/quickstart/. Minutes on a 2-core CPU.
quickstart: install
	$(BIN)/python -m relayjax.quickstart --out runs/quickstart

lint:
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format:
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# Test files run in parallel worker processes (pytest-xdist), one file per worker so that a module's
# trained fixtures are built once: MJX's compiles are single-threaded, so 2 workers nearly halve
# the suite's time on a 2-core CPU. Files go out slowest first (tests/conftest.py orders them;
# --no-loadscope-reorder keeps that order instead of xdist's most-tests-first). TEST_WORKERS=0
# runs it in one process.
TEST_WORKERS ?= auto
test: install lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=15

# The loop to run while coding: every test not marked slow (no lint, same workers). `make test`
# stays the whole suite and is what CI runs.
test-fast: install
	$(BIN)/python -m pytest -q -m "not slow" -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder
