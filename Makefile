# Quick start: `make run` (the default scenario with its figures) and `make test` (the whole suite).
# Both create .venv on first use; only Python 3.11+ and make are needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test test-fast lint bench clean

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	# MAVProxy for tests/test_mavproxy.py, without the vtk/opencv its map3d module pulls in
	$(PY) -m pip install --quiet defusedxml pyserial
	$(PY) -m pip install --quiet --no-deps 'MAVProxy==1.8.75' pynmeagps
	# numba's cache, once: no run compiles its kernels inside its own timing (ycable/harness/kernels.py)
	$(PY) -m ycable.harness.kernels
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/ycable sitl scenario1

# the whole suite, what CI runs: lint, the layering contract, every test (unit, network, processes)
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports --no-cache
	$(PY) -m pytest -q

# the unit tier: pure logic in memory, no sockets, no processes (tests/conftest.py enforces it); < 1 min
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not processes and not network"

# style and the layering contract (pyproject.toml [tool.importlinter]): imports point down
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports --no-cache

bench: $(STAMP)
	$(PY) bench/sim_speed.py
	$(PY) bench/sitl_speed.py

clean:
	rm -rf $(VENV) runs .pytest_cache
