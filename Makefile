# Two entry points: `make demo` (the paper's Section 4.1 case) and `make test`.
# Each creates .venv if absent and installs the project with the pinned versions.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.kdto-installed
OUT    ?= results
export JAX_ENABLE_X64 := 1
export PYTHONUNBUFFERED := 1
# XLA:CPU's thread pools are sized to one worker by kdto itself (`import kdto` sets NPROC=1;
# kdto/config.py, docs/decisions/cpu-thread-pool.md); nothing to do here.

.PHONY: install demo test test-slow lint format bench docs notebooks render-deps clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev,bench]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP) render-deps
	$(BIN)/kdto demo --out $(OUT)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# The API reference is built too (warnings are errors): a docstring that breaks it fails CI.
test: lint docs
	$(BIN)/python -m pytest -n 2 --dist loadgroup

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_batch.py --quick

# Execute the notebooks at full size and store them with their outputs (figures embedded).
notebooks: $(STAMP)
	$(BIN)/python notebooks/execute.py

# The API reference from the docstrings (mkdocs + mkdocstrings): the `docs` extra, pinned by
# constraints.txt, into the same .venv; warnings are errors; the site goes to site/.
DOCS_STAMP := $(VENV)/.kdto-docs-installed
$(DOCS_STAMP): pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[docs]"
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

# Headless OpenGL for the snapshots / GIF of `kdto simulate` (MuJoCo's offscreen renderer): EGL
# through Mesa (libegl1, libgl1-mesa-dri), OSMesa (libosmesa6) as the fallback.  Installs them
# only where apt-get exists and we are root; otherwise prints what to install.
GL_PROBE := import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()
render-deps: $(STAMP)
	@if MUJOCO_GL=egl PYOPENGL_PLATFORM=egl $(BIN)/python -c "$(GL_PROBE)" >/dev/null 2>&1; then \
		echo "render-deps: EGL offscreen rendering works"; \
	elif command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
		apt-get update -q && apt-get install -y -q --no-install-recommends \
			libegl1 libgl1-mesa-dri libosmesa6; \
	else \
		echo "render-deps: no headless OpenGL found; as root install libegl1 libgl1-mesa-dri"; \
		echo "  (or libosmesa6 and set MUJOCO_GL=osmesa); kdto simulate skips rendering without it"; \
	fi

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache .ruff_cache
