# Two commands, each doing its own setup on a fresh machine:
#   make pour   the paper's experiment on the CPU, with the defaults
#   make test   the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

.PHONY: pour test baselines benchmark
pour: $(STAMP)
	$(PY) experiments/pour.py

baselines: $(STAMP)
	$(PY) experiments/baselines.py

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup tests

benchmark: $(STAMP)
	$(PY) experiments/benchmark.py
