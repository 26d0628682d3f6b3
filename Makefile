# Two commands on a fresh machine:  `make quickstart`  and  `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install quickstart test lint format

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

install: $(BIN)/python
	$(BIN)/python -m pip install -q -e ".[dev]"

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

test: install lint
	$(BIN)/python -m pytest -q
