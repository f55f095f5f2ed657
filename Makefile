# The two set-up commands of the README: `make demo` (the main job) and `make test`.
# Both create .venv/ at the repo root when it is missing and install everything needed.
# torch is pinned at install time (torch==2.13.0, a CPU build on these machines); pyproject
# declares torch>=2.2 so GPU users keep their own build.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.archtools-installed

.PHONY: demo test test-fast lint typecheck bench reports clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	DS_BUILD_OPS=0 $(PY) -m pip install -q torch==2.13.0 -e '.[dev,counters,slurm,deploy]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/archtools demo

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check archtools tests
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

bench: $(STAMP)
	for b in flops budget search analysis supernet; do $(VENV)/bin/archtools bench $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
