# Two commands on a fresh machine: `make run` (server on the sim rig) and `make test`.
# `make run` installs what running needs (`pip install -e .`); `make test` adds the extras and
# the development tools (`.[dev]`: pytest, ruff, Playwright, PyElastica, Dask, the notebook's
# kernel, ...), so a first `make run` does not wait for them.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
RUN_STAMP := $(VENV)/.installed-run
DEV_STAMP := $(VENV)/.installed-dev

.PHONY: run run3d test lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(RUN_STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e .
	touch $(RUN_STAMP)

$(DEV_STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(DEV_STAMP) $(RUN_STAMP)

run: $(RUN_STAMP)
	$(BIN)/softarm serve --rig rigs/sim.toml

# The 3D arm (issue 38): three muscles around the backbone, two cameras, the 3D controller.
run3d: $(RUN_STAMP)
	$(BIN)/softarm serve --rig rigs/sim_ring3.toml

test: $(DEV_STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -rfEs

lint: $(DEV_STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
