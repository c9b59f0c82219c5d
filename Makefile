# Two entry points: `make demo` (the paper's Section 4.1 case) and `make test`.
# Each creates .venv if absent and installs the project with the pinned versions.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.kdto-installed
OUT    ?= results
export JAX_ENABLE_X64 := 1
export PYTHONUNBUFFERED := 1

.PHONY: install demo test test-slow lint format bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev,bench]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/kdto demo --out $(OUT)

lint: $(STAMP)
	$(BIN)/ruff check kdto tests benchmarks examples notebooks
	$(BIN)/ruff format --check kdto tests benchmarks examples notebooks

format: $(STAMP)
	$(BIN)/ruff format kdto tests benchmarks examples notebooks
	$(BIN)/ruff check --fix kdto tests benchmarks examples notebooks

test: lint
	$(BIN)/python -m pytest -n 2 --dist loadgroup

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_batch.py --quick

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache .ruff_cache
