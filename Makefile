# Set-up and the two main jobs. Everything installs into .venv from pyproject.toml.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: run test lint bench clean

$(BIN)/hil: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

# The optional extras the tests cover: ros2 (rclpy, Fast DDS and the message wheels; no ROS
# install) for the bridge's interop tests, cluster (Dask) for the cluster sweeps. `make run`
# does without them.
$(VENV)/.extras: $(BIN)/hil
	$(BIN)/pip install --quiet -e '.[dev,ros2,cluster]'
	touch $@

run: $(BIN)/hil  ## the default emulation: nominal scenario, PD, lockstep, embedded Zenoh router
	$(BIN)/hil run nominal --out runs/nominal

# Two pytest workers (pytest-xdist), each test file on one of them (--dist loadscope; the
# files that share a session fixture together, tests/conftest.py): on 2 cores the suite's
# realtime waits and start-ups overlap (31 -> 13-18 min under ../shared/tools/busy). One worker:
# `make test TEST_WORKERS=0`.
TEST_WORKERS ?= 2

test: $(BIN)/hil $(VENV)/.extras  ## the import contracts (docs/architecture.md), then every test
	$(BIN)/lint-imports
	$(BIN)/python -m pytest $(if $(filter 0,$(TEST_WORKERS)),-p no:xdist,-n $(TEST_WORKERS) --dist loadscope --no-loadscope-reorder)

lint: $(BIN)/hil
	$(BIN)/ruff check shared services hil tests examples scripts
	$(BIN)/mypy
	$(BIN)/lint-imports

bench: $(BIN)/hil
	$(BIN)/hil bench

clean:
	rm -rf $(VENV) runs
