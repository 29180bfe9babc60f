# make demo: set up .venv (all dependencies from PyPI) and run the main job.
# make test: set up .venv and run the test suite.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.deps-stamp
# ros2run-style lookups (ament_index_python) need the venv prefix on AMENT_PREFIX_PATH.
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export MPLBACKEND := Agg
# DDS discovery stays on this machine (override for a real multi-host setup).
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: setup install demo test bench reproduce clean

$(STAMP): setup.py package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet ".[ros,test,sweep,robots]"
	touch $(STAMP)

# the message package sooc_interfaces (ament_cmake + rosidl), built from the PyPI wheels into the venv
IFACES := $(VENV)/.interfaces-stamp
$(IFACES): $(STAMP) interfaces/build.py $(wildcard interfaces/sooc_interfaces/* interfaces/sooc_interfaces/*/*)
	$(PY) interfaces/build.py
	touch $(IFACES)

setup: $(STAMP) $(IFACES)

# Foxglove's own bag readers (npm) for the tests that decode our bags as Foxglove does; without
# npm on the machine those tests are skipped, saying so
NPM := $(shell command -v npm 2>/dev/null)
FOXGLOVE := test/foxglove/node_modules/.package-lock.json
$(FOXGLOVE): test/foxglove/package.json test/foxglove/package-lock.json
	cd test/foxglove && npm ci --no-audit --no-fund --loglevel=error

# Always reinstall the package itself (not its dependencies) so the venv runs the current tree.
install: setup
	$(PY) -m pip install --quiet --no-deps --force-reinstall .

demo: install
	$(VENV)/bin/sooc demo

test: install $(if $(NPM),$(FOXGLOVE))
	cd test && ../$(PY) -m pytest -q -p no:cacheprovider --durations=25 .

bench: install
	$(VENV)/bin/sooc bench

reproduce: install
	$(VENV)/bin/sooc reproduce all --out out/reproduce

clean:
	rm -rf $(VENV) build *.egg-info out
