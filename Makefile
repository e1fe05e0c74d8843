# Two entry points (see README): `make demo` and `make test`. Both set up what they need.
PYTHON ?= python3
VENV ?= .venv
WORKSPACE ?= mapreview-workspace
STAMP := $(VENV)/.installed

.PHONY: demo test setup system-deps bench

demo: setup
	$(VENV)/bin/mapreview --workspace $(WORKSPACE) demo $(DEMO_ARGS)

test: setup
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

setup: system-deps $(STAMP)

system-deps:
	@bash scripts/system-deps.sh

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[dev]'
	touch $(STAMP)
