# One-command set-up: every target creates .venv if missing and installs what it needs once.
# A stamp per requirements file means a second `make test` reinstalls nothing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check
export PYTHONUNBUFFERED := 1

.PHONY: demo test bench lint clean

$(PY):
	$(PYTHON) -m venv $(VENV)

# tf2_msgs and nav2_msgs are generated from interfaces/ (skipped where a distro has them);
# a failed build is reported and the stack then runs without TF and the Nav2 actions.
INTERFACES := requirements-interfaces.txt mdp_planner/tools/build_interfaces.py \
	$(shell find interfaces -type f ! -name "*.md")

$(VENV)/.runtime: requirements.txt setup.py setup.cfg package.xml $(INTERFACES) | $(PY)
	$(PIP) install -q -r requirements.txt
	$(PIP) install -q --no-deps --no-build-isolation -e .
	$(PY) mdp_planner/tools/build_interfaces.py --keep-going
	@# Byte-compiled now, as a non-editable install would be: each node process then starts
	@# without compiling the package (~0.3 s where PYTHONDONTWRITEBYTECODE is set).
	$(PY) -m compileall -q mdp_planner
	touch $@

$(VENV)/.test: requirements-test.txt $(VENV)/.runtime
	$(PIP) install -q -r requirements-test.txt
	touch $@

$(VENV)/.bench: requirements-bench.txt $(VENV)/.test
	$(PIP) install -q -r requirements-bench.txt
	touch $@

demo: $(VENV)/.runtime
	$(VENV)/bin/stack --demo --record demo_run.json --png demo.png

test: $(VENV)/.test
	$(PY) -m pytest -q test

lint: $(VENV)/.test
	$(PY) -m pytest -q test/test_lint.py

bench: $(VENV)/.bench
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) build install log *.egg-info
