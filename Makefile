# focusloop: the two set-up commands are `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: venv demo test lint typecheck unit slow bench clean

venv: $(STAMP)

# Install once per change of pyproject.toml. torch is pinned to the CPU build
# that lies on these machines' disk; an unpinned torch downloads several GB.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check sim_bench model_export service tests
	$(VENV)/bin/ruff format --check sim_bench model_export service tests

typecheck: $(STAMP)
	$(VENV)/bin/mypy

unit: $(STAMP)
	$(PY) -m pytest -q

test: lint typecheck unit

slow: $(STAMP)
	$(PY) -m pytest -q -m slow

demo: $(STAMP)
	$(PY) -m sim_bench.demo

bench: $(STAMP)
	$(VENV)/bin/sim-bench bench
	$(VENV)/bin/focusloop bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
