# agonist_ros: the two commands a newcomer runs here (`make demo`, `make test`).
# Both create .venv from requirements.txt when it is missing or older than the pins or
# setup.py / setup.cfg, with this checkout installed into it (editable), so every executable
# of setup.py runs as .venv/bin/<name>.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: all venv test lint demo reproduce bench clean

all: test

venv: $(STAMP)

# The editable install goes through PEP 660 (--use-pep517), whose console scripts pip writes
# to .venv/bin; setup.cfg's [develop] script_dir (lib/agonist_ros, for colcon) applies only to
# `setup.py develop`. Its import hook comes after PYTHONPATH, so a colcon install on
# PYTHONPATH (test/conftest.py's colcon_install) is what its processes import.
$(STAMP): requirements.txt setup.py setup.cfg
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@touch $(VENV)/COLCON_IGNORE
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation \
	  --use-pep517 -e .
	@touch $(STAMP)

# Lint (ament_flake8 / ament_pep257, as `colcon test` does) and every test layer.
test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(PY) -m pytest test/test_flake8.py test/test_pep257.py

# The feedforward solve of every shipped config, then the live simulated graph (all nodes,
# plant_sim on a private virtual CAN bus) running the step-response protocol (section 5.2):
# -30 and -60 deg at Ac 0.15 MPa, feedforward then PID. Report, PNG and MCAP bag land in
# trials/<timestamp>/.
demo: $(STAMP)
	$(PY) -m agonist_ros.experiments.config_table one_dof index_finger
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-$$(( $$$$ % 100 + 1 ))} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
	  $(PY) -m agonist_ros.nodes.trial_runner --launch-sim one_dof --out trials

# The paper's experiments reproduced offline on the simulator, on 10 seeds in two worker
# processes: report.md (every claim over the seeds), figures and calibrated YAMLs.
reproduce: $(STAMP)
	$(PY) -m agonist_ros.experiments.reproduce --out reproduce_out

bench: $(STAMP)
	$(PY) bench/core_step.py --markdown
	$(PY) bench/sim_speed.py

clean:
	rm -rf build install log .pytest_cache
