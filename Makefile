# Two commands on a fresh machine with only Python 3.11+ and make:
#   make demo   creates .venv, installs the project, runs the main job (hil-sim run)
#   make test   creates .venv if needed, installs with test extras, runs the whole suite on every core
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test soak bench docs clean

$(VENV)/.installed: pyproject.toml
	@echo "make: installing into $(VENV): numpy, Pinocchio, numba, python-can, foxglove-sdk and the rest (about a minute, 0.5 GB)"
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install --progress-bar off -e '.[test]' | grep -E '^(Collecting|Successfully)' || true
	@$(PY) -c "import joint_firmware, hil_sim, host_tools" && touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/hil-sim run

test: $(VENV)/.installed
	$(PY) -m pytest -q -n auto

soak: $(VENV)/.installed
	JCS_SOAK_EXAMPLES=500 $(PY) -m pytest -q tests/test_firmware_stateful.py

bench: $(VENV)/.installed
	$(PY) bench/run_all.py > docs/BENCHMARKS.md.new; status=$$?; mv docs/BENCHMARKS.md.new docs/BENCHMARKS.md; exit $$status

docs: $(VENV)/.installed
	$(PY) -m joint_firmware.params --markdown > docs/PARAMETERS.md
	$(PY) -m joint_firmware.protocol --markdown > docs/PROTOCOL.md
	$(PY) -m joint_firmware.faults --markdown > docs/FAULTS.md

clean:
	rm -rf $(VENV) build *.egg-info
