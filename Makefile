# One venv, torch pinned to the CPU wheel that lies on this machine's disk; then the project with dev extras.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH_PIN := torch==2.13.0
EXTRAS := dev,export,ray
# The lock file of this Python (make lock refreshes it); without one, pip resolves pyproject's ranges.
PYVER := $(shell $(PY) -c 'import sys; print(f"{sys.version_info[0]}{sys.version_info[1]}")')
LOCK := requirements/lock-py$(PYVER).txt
CONSTRAINTS := $(if $(wildcard $(LOCK)),-c $(LOCK),)

.PHONY: setup lock test test-fast lint demo bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile $(wildcard $(LOCK))
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade-strategy only-if-needed pip
	$(BIN)/python -m pip install --quiet $(TORCH_PIN) $(CONSTRAINTS)
	$(BIN)/python -m pip install --quiet -e '.[$(EXTRAS)]' $(TORCH_PIN) $(CONSTRAINTS)
	touch $(STAMP)

# Re-resolve every dependency in a scratch venv and write this Python's lock file (commit it).
lock:
	rm -rf build/lock-venv && $(PY) -m venv build/lock-venv
	build/lock-venv/bin/python -m pip install --quiet $(TORCH_PIN)
	build/lock-venv/bin/python -m pip install --quiet '.[$(EXTRAS)]' $(TORCH_PIN)
	mkdir -p requirements
	build/lock-venv/bin/python -m pip freeze | grep -v '^esnet-orchestrator' > $(LOCK)
	rm -rf build/lock-venv
	@echo "wrote $(LOCK)"

test: setup
	$(BIN)/python -m pytest -q --durations=20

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
