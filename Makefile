# Two entry points for a fresh machine: `make demo` and `make test` (each sets everything up).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CHROMIUM := /usr/bin/chromium
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test check lint bench replicate clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	# MAVProxy for the interop flight (tests/test_links_field.py): its console alone, without the
	# OpenCV and VTK its map and GUI modules pull in
	$(BIN)/python -m pip install -q --no-deps MAVProxy
	touch $(STAMP)

# The dashboard's browser tests drive Debian's Chromium (Playwright never downloads a browser here).
$(CHROMIUM):
	$(SUDO) apt-get update -qq
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium

demo: $(STAMP)
	$(BIN)/swarm demo

# Two pytest workers (pytest-xdist): the flights mostly wait on simulated time, so two run side by
# side on a 2-core machine in about half the serial time; WORKERS=0 runs the suite in one process.
WORKERS ?= 2

test: $(STAMP) $(CHROMIUM)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(WORKERS)

# The fast tier while developing: everything but the whole-mission flights (pytest -m flight).
check: $(STAMP) $(CHROMIUM)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(WORKERS) -m "not flight"

lint: $(STAMP)
	$(BIN)/ruff check .

replicate: $(STAMP)
	$(BIN)/swarm replicate

bench: $(STAMP)
	$(BIN)/swarm bench

clean:
	rm -rf $(VENV) out logs
