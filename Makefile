# focusloop: the two set-up commands are `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: venv demo test lint typecheck unit slow bench model clean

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
	$(VENV)/bin/focusloop bench --start-daemon

# The shipped default model from scratch (docs/model-card.md): an S4 data set
# whose diversity is drawn per batch from 130-230 nm, the validity ramp, 40
# epochs on the CPU, export with the measured valid range.
# About 12 minutes on a 2-core machine; every step resumes if interrupted.
DATA ?= data/model
RUNS ?= runs
model: $(STAMP)
	$(VENV)/bin/sim-bench generate --scenario S4 --seed 52 --exposures 27000 --diversity-range-nm 130 230 --out $(DATA)/S4div --workers 2
	$(VENV)/bin/model-export valid-ramp --scenario S4 --seed 7 --out $(DATA)/S4-validity
	$(VENV)/bin/model-export train --scenario S4 --data $(DATA)/S4div --epochs 40 --seed 0 --out $(RUNS)/default-S4div --resume
	$(VENV)/bin/model-export export --checkpoint $(RUNS)/default-S4div/best.pt --data $(DATA)/S4div --ramp $(DATA)/S4-validity --out service/models/focus_default.onnx --time

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
