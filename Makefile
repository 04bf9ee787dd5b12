# Two commands, each doing its own setup on a fresh machine:
#   make pour   the paper's experiment on the CPU, with the defaults
#   make test   the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# uv resolves and installs the same packages as pip in a third of the time (25 s against 62 s
# on a 2-core machine, no cache, 2026-12-22); --compile-bytecode as pip does, so the first imports
# need not compile them. uv reads no pip.conf: where it cannot install (an index only pip is
# configured for), pip does.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	($(PY) -m pip install -q uv && $(PY) -m uv pip install -q --compile-bytecode --python $(PY) -e '.[dev]') \
	  || $(PY) -m pip install -q -e '.[dev]'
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
