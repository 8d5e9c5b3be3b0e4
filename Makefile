# Quick start: `make run` (the default scenario with its figures) and `make test` (the whole suite).
# Both create .venv on first use; only Python 3.11+ and make are needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test lint bench clean

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	# MAVProxy for tests/test_mavproxy.py, without the vtk/opencv its map3d module pulls in
	$(PY) -m pip install --quiet defusedxml pyserial
	$(PY) -m pip install --quiet --no-deps 'MAVProxy==1.8.75' pynmeagps
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/ycable sitl scenario1

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: $(STAMP)
	$(PY) bench/sim_speed.py
	$(PY) bench/sitl_speed.py

clean:
	rm -rf $(VENV) runs .pytest_cache
