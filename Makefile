# The two set-up commands of the README: `make demo` (the main job) and `make test`.
# Both create .venv/ at the repo root when it is missing and install everything needed.
# torch is pinned at install time (torch==2.13.0, a CPU build on these machines); pyproject
# declares torch>=2.2 so GPU users keep their own build.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.archtools-installed

.PHONY: demo test test-durations test-fast lint typecheck bench reports clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	DS_BUILD_OPS=0 $(PY) -m pip install -q torch==2.13.0 -e '.[dev,counters,slurm,deploy]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/archtools demo

# Two processes (pytest-xdist; PYTEST_WORKERS=1 runs in one): tests sharing an expensive
# fixture stay on one worker (tests/conftest.py groups them; --dist loadgroup).
PYTEST_WORKERS ?= 2
PYTEST_PARALLEL = $(if $(filter 1,$(PYTEST_WORKERS)),,-n $(PYTEST_WORKERS) --dist loadgroup)
# More pytest flags, e.g. `make test PYTEST_ARGS=--durations=25` (the slowest tests).
PYTEST_ARGS ?=

test: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_PARALLEL) $(PYTEST_ARGS)

# Rewrite tests/durations.json (each test's seconds; conftest.py starts the longest work first).
test-durations: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_PARALLEL) --write-durations tests/durations.json $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_PARALLEL) -m "not slow" $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check archtools tests
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

bench: $(STAMP)
	for b in flops budget search analysis supernet; do $(VENV)/bin/archtools bench $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
