# One venv, torch pinned to the CPU wheel that lies on this machine's disk; then the project with dev extras.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH_PIN := torch==2.13.0

.PHONY: setup test test-fast lint demo bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade-strategy only-if-needed pip
	$(BIN)/python -m pip install --quiet $(TORCH_PIN)
	$(BIN)/python -m pip install --quiet -e '.[dev]' $(TORCH_PIN)
	touch $(STAMP)

test: setup
	$(BIN)/python -m pytest -q

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

lint: setup
	$(BIN)/ruff check esnet stages orchestrator tests benchmarks

DEMO := pipelines/demo/sf_k.yaml pipelines/demo/ds_k.yaml pipelines/demo/ds_sf_k.yaml pipelines/demo/sf_ds_k.yaml pipelines/demo/sgbm.yaml

# The four demo schedules on the bundled synthetic world (shared prefixes computed once), then the comparison.
demo: setup
	$(BIN)/orchestrate run $(DEMO)
	$(BIN)/orchestrate compare $(DEMO)

bench: setup
	$(BIN)/python benchmarks/inference.py

clean:
	rm -rf $(VENV) build *.egg-info
