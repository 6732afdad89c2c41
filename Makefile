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

# The ROS 2 wheels (rclpy, Fast DDS, the message packages; no ROS install) for the bridge's
# interop tests; `make run` does without them.
$(VENV)/.ros2: $(BIN)/hil
	$(BIN)/pip install --quiet -e '.[dev,ros2]'
	touch $@

run: $(BIN)/hil  ## the default emulation: nominal scenario, PD, lockstep, embedded Zenoh router
	$(BIN)/hil run nominal --out runs/nominal

test: $(BIN)/hil $(VENV)/.ros2  ## the import contracts (docs/architecture.md), then every test
	$(BIN)/lint-imports
	$(BIN)/python -m pytest

lint: $(BIN)/hil
	$(BIN)/ruff check shared services hil tests examples scripts
	$(BIN)/mypy
	$(BIN)/lint-imports

bench: $(BIN)/hil
	$(BIN)/hil bench

clean:
	rm -rf $(VENV) runs
