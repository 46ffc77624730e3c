# quad2d: the two commands a fresh machine needs are `make demo` and `make test`.
# Both create the virtual environment .venv themselves.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    ?= runs/plan

# DDS stays on this machine and every run gets its own domain (1..87, the tests' share of
# ROS 2's safe 0..101: tests/ros_helpers.py) and log folder.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 87 + 1 )))
export ROS_HOME ?= $(CURDIR)/.ros
export ROS_LOG_DIR ?= $(CURDIR)/.ros/log
export MPLBACKEND ?= Agg

.PHONY: demo test test-fast test-install test-latest lint bench plan clean constraints

# constraints.txt pins every package to the versions CI last tested; setup.cfg
# holds the ranges a user's `pip install .` may resolve (see docs/dependencies.md).
$(STAMP): setup.cfg setup.py package.xml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e ".[ros,test,crosscheck]"
	$(PY) tools/install_ros_layout.py --prefix $(VENV) > /dev/null
	# compile the numba kernels once into their cache (else the first MPC process pays for it)
	$(VENV)/bin/quad2d-warm-up
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/quad2d-demo $(DEMO_ARGS)

plan: $(STAMP)
	$(VENV)/bin/quad2d-plan --out $(OUT)

test: $(STAMP)
	$(PY) -m pytest -q tests

# The pure tests only (no DDS, no processes; the tests marked `dds` are skipped).
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not dds" tests

# Only the README's pip path: a fresh `pip install '.[ros]'` into a temp venv, the
# warm-up, the lib/quad2d wrappers from a shell without the venv (about 2 min).
test-install: $(STAMP)
	$(PY) -m pytest -q -m slow tests

# The newest releases setup.cfg allows (LATEST_FLAGS=--unbounded: newer than our
# upper bounds too), in a venv of their own, through the same tests.
LATEST_VENV  ?= .venv-latest
LATEST_FLAGS ?=
test-latest:
	rm -rf $(LATEST_VENV)
	$(PYTHON) -m venv $(LATEST_VENV)
	$(LATEST_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(PYTHON) tools/requirements.py $(LATEST_FLAGS) > $(LATEST_VENV)/requirements.txt
	$(LATEST_VENV)/bin/python -m pip install --quiet --upgrade -r $(LATEST_VENV)/requirements.txt
	$(LATEST_VENV)/bin/python -m pip install --quiet --no-deps -e .
	$(LATEST_VENV)/bin/python tools/install_ros_layout.py --prefix $(LATEST_VENV) > /dev/null
	$(LATEST_VENV)/bin/python -m pip freeze --exclude-editable > $(LATEST_VENV)/tested.txt
	$(LATEST_VENV)/bin/python -m pytest -q tests
	@echo "test-latest passed with the versions in $(LATEST_VENV)/tested.txt"

# Refresh the pins from what `make test-latest` installed and passed with.
constraints:
	test -f $(LATEST_VENV)/tested.txt || { echo "run make test-latest first"; exit 1; }
	cp $(LATEST_VENV)/tested.txt constraints.txt

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) bench/bench_plan.py --repeats 10

clean:
	rm -rf $(VENV) $(LATEST_VENV) .ros build install log runs plan *.egg-info
