# Two entry points do all the set-up on a fresh Debian 12/13 machine:
#   make run    install what is missing, start the service (demo volume at /)
#   make test   install what is missing, run the whole test suite
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: run test setup system-deps browser-deps bench clean

system-deps:
	@deploy/install-system-deps.sh

browser-deps:
	@deploy/install-system-deps.sh --browser

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

setup: system-deps $(STAMP)

run: setup
	$(VENV)/bin/voxlight serve

test: setup browser-deps
	$(PY) -m pytest -q -ra

bench: setup
	$(PY) -m pip install -q -e '.[bench]'
	$(PY) bench/run_quick.py

clean:
	rm -rf $(VENV) tests/artifacts
