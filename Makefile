# quad2d: the two commands a fresh machine needs are `make demo` and `make test`.
# Both create the virtual environment .venv themselves.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    ?= runs/plan

# DDS stays on this machine and every run gets its own domain and log folder.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 100 + 100 )))
export ROS_HOME ?= $(CURDIR)/.ros
export ROS_LOG_DIR ?= $(CURDIR)/.ros/log
export MPLBACKEND ?= Agg

.PHONY: demo test lint bench plan clean

$(STAMP): setup.cfg setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[ros,test,crosscheck]"
	# compile the numba kernels once into their cache (else the first MPC process pays ~10 s)
	$(PY) -c "from quad2d_mpc.newton import warm_up; warm_up()"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/quad2d-demo $(DEMO_ARGS)

plan: $(STAMP)
	$(VENV)/bin/quad2d-plan --out $(OUT)

test: $(STAMP)
	$(PY) -m pytest -q tests

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) bench/bench_plan.py --repeats 10

clean:
	rm -rf $(VENV) .ros build install log runs plan *.egg-info
