# Quick start: `make demo`, `make test`. `make setup` is the idempotent install both use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/bronchopt demo --out out/demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/bench_render.py
	$(PY) benchmarks/bench_prepare.py

clean:
	rm -rf out .pytest_cache
