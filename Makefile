# Two entry points (see README): `make demo` runs the main job, `make test` runs the whole suite.
# Both create .venv on first use; dev installs pin torch==2.13.0 (the CPU build on local disk).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

.PHONY: venv demo test lint
venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/flightstack sitl --scenario wall --headless --save runs/sitl-wall

lint: $(STAMP)
	$(PY) -m ruff check .

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q
	tools/check_rerun039.sh $(VENV)
