# The README's two commands: `make demo` and `make test`. Each sets itself up on a fresh machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# DDS traffic stays on this machine; a domain of our own so parallel runs don't hear each other.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 42
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export MPLBACKEND := Agg

.PHONY: venv reinstall demo test lint bench results clean mutation sysdeps

venv: $(STAMP)

# Python only: `make demo` and everything but the network tests need no root.
$(STAMP): requirements.txt setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation .
	touch $(STAMP)

# The package is reinstalled on every run so the venv never runs stale code.
reinstall: $(STAMP)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation --force-reinstall .

# The paper's 1100 Hz experiment: offline truth, then the three nodes in lockstep over ROS
# topics, recorded to MCAP, analysed from the bag alone, figures written.
DEMO_BAG := runs/demo-$(shell date +%Y%m%d-%H%M%S)
demo: reinstall
	$(VENV)/bin/ude-piezo simulate --frequency 1100 --duration 0.5
	$(VENV)/bin/ude-piezo experiment --frequency 1100 --duration 0.5 --bag $(DEMO_BAG)
	$(VENV)/bin/ude-piezo analyze $(DEMO_BAG) --plots $(DEMO_BAG)/figures
	@echo "demo: bag $(DEMO_BAG), figure $(DEMO_BAG)/figures/fig6.png"

# Lint, types and import layering (ruff.toml, mypy.ini, .importlinter): run before the tests,
# so CI fails on any of them.
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy ude_piezo_control
	$(VENV)/bin/lint-imports

# System packages (tcpdump, iproute2; installing them needs root): only for the network tests in
# test/net, which `make test` runs.
sysdeps:
	sh tools/install_system_deps.sh

test: sysdeps reinstall lint
	$(PY) -m pytest -q test

bench: reinstall
	$(PY) bench/sim_speed.py
	$(PY) bench/ros_loop.py
	$(PY) bench/wallclock_rate.py
	$(PY) bench/bags.py
	$(PY) bench/replay.py

# Regenerates docs/results.md (tables and figures, each with the command that made it).
results: reinstall
	$(PY) tools/make_results.py

# Curated mutation testing of core/ and the bag writer/reader against the fast test dirs, one
# mutant at a time; stops starting mutants after MUTATION_BUDGET_S. Report: docs/mutation.md.
MUTATION_BUDGET_S ?= 5400
mutation: reinstall
	$(PY) tools/mutation.py --budget-s $(MUTATION_BUDGET_S)

clean:
	rm -rf $(VENV) build *.egg-info
