# agonist_ros: the two commands a newcomer runs here (`make demo`, `make test`).
# Both create .venv from requirements.txt when it is missing or older than the pins.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: all venv test lint demo reproduce bench clean

all: test

venv: $(STAMP)

$(STAMP): requirements.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@touch $(VENV)/COLCON_IGNORE
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	@touch $(STAMP)

# Lint (ament_flake8 / ament_pep257, as `colcon test` does) and every test layer.
test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(PY) -m pytest test/test_flake8.py test/test_pep257.py

demo: $(STAMP)
	$(PY) -m agonist_ros.experiments.config_table

bench: $(STAMP)
	$(PY) bench/core_step.py

clean:
	rm -rf build install log .pytest_cache
