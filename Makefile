# Two commands do all set-up on a fresh machine:
#   make demo   -> builds .venv, flies the thesis 1-vs-1 match through MAVSDK in lockstep, as fast as the machine allows,
#                  writes logs/<UTC>_one_vs_one.mcap, .result.json and a Rerun .rrd
#   make test   -> builds .venv, lints (ruff), type-checks (mypy) and runs the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
MISSION ?= missions/one_vs_one.toml
SPEED ?= max

.PHONY: demo test bench clean-venv

$(VENV)/.installed: pyproject.toml $(wildcard sitl_peg/*/*.c sitl_peg/*/*.h)
	python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[test]'
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/sitl-peg run $(MISSION) --speed-factor $(SPEED) --log-dir logs/ --save-rrd

test: $(VENV)/.installed
	$(VENV)/bin/ruff check sitl_peg tests
	$(VENV)/bin/mypy
	$(VENV)/bin/python -m pytest -q -n 2

bench: $(VENV)/.installed
	for a in vehicle guidance match log campaign faults; do $(VENV)/bin/sitl-peg bench $$a; done

clean-venv:
	rm -rf $(VENV)
