# Two entry points (see README): `make demo` and `make test`. Both set up what they need.
PYTHON ?= python3
VENV ?= .venv
WORKSPACE ?= mapreview-workspace
STAMP := $(VENV)/.installed

.PHONY: demo test lint setup system-deps bench

demo: setup
	$(VENV)/bin/mapreview --workspace $(WORKSPACE) demo $(DEMO_ARGS)

test: setup lint
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

# Every stage timed from scratch on the demo drive (BENCH_ARGS='--sequence DIR' adds real ones).
bench: setup
	$(VENV)/bin/mapreview --workspace $(WORKSPACE) bench --json bench.json $(BENCH_ARGS)

lint: setup
	$(VENV)/bin/ruff check .

setup: system-deps $(STAMP)

system-deps:
	@bash scripts/system-deps.sh

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[dev]'
	touch $(STAMP)
