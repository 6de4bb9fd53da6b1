# The two commands of the README: `make demo` and `make test`. Both create .venv if missing.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.pickreach-installed
PYTEST_WORKERS ?= 2   # pytest-xdist processes (make test PYTEST_WORKERS=1: one)

.PHONY: demo test lint bench models lcm-gen clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m examples.hmi_reach $(ARGS)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) -m benchmarks.run_all

models: $(STAMP)
	$(PY) -m models.make_models

# The Python of our LCM messages, from diagram/lcm/*.lcm (committed; tests/test_lcm.py checks
# that it equals a fresh generation).
lcm-gen: $(STAMP)
	rm -rf diagram/lcm/pickreach_lcm
	$(VENV)/bin/lcm-gen -p --ppath diagram/lcm diagram/lcm/*.lcm

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
