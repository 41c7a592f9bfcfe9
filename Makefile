# Two set-up commands: `make demo` and `make test`. Each creates .venv when missing and installs into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# torch by a broad range. The upper bound keeps pip on a CPU build where one is on local disk instead of
# pulling a multi-GB CUDA build; override it elsewhere, e.g. `make test TORCH_SPEC='torch>=2.3'`.
TORCH_SPEC ?= torch>=2.3,<2.14
PIP := $(BIN)/python -m pip install --quiet --disable-pip-version-check

.PHONY: demo test install install-dev lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(PIP) "$(TORCH_SPEC)"
	$(PIP) -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(BIN)/python
	$(PIP) "$(TORCH_SPEC)"
	$(PIP) -e ".[dev]"
	touch $@ $(VENV)/.installed

install: $(VENV)/.installed
install-dev: $(VENV)/.installed-dev

demo: install
	$(BIN)/character-rl demo

# mypy checks the package's types first (configured in pyproject.toml), then pytest runs the suite. pytest's
# exit status passes through as is: 5, no test collected, is a failure too (the project has tests).
test: install-dev
	$(BIN)/python -m mypy
	$(BIN)/python -m pytest -q

lint: install-dev
	$(BIN)/ruff check character_rl tests benchmarks runners

bench: install
	$(BIN)/python benchmarks/sim_step.py
	$(BIN)/python benchmarks/env_step.py
	$(BIN)/python benchmarks/train_step.py
	$(BIN)/python benchmarks/inference.py

clean:
	rm -rf $(VENV) runs/demo
