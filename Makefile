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

# pytest-xdist workers: two for the whole suite on a 2-core machine (four finished sooner but failed
# timing tests on a shared machine), three for the fast tier, whose tests mostly wait on sockets
# (docs/testing.md). `--dist loadgroup` keeps the tests that share a module-scoped
# flight or recording on one worker (xdist_group); tests/conftest.py starts the longest first
# (--no-loadscope-reorder: xdist keeps that order). WORKERS=0 / CHECK_WORKERS=0: one process.
WORKERS ?= 2
CHECK_WORKERS ?= 3
DIST = --dist loadgroup --no-loadscope-reorder

# The `alone` test loads the machine on purpose (six CPU-busy processes): after the others.
test: $(STAMP) $(CHROMIUM)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(WORKERS) $(if $(filter 0,$(WORKERS)),,$(DIST)) -m "not alone" --durations=25 -rxX
	$(BIN)/python -m pytest -q -n 0 -m alone -rxX

# The fast tier while developing (docs/testing.md): the unit tests, a nominal flight and the
# safety flights marked `check`; not the other flights (`flight`) nor the slow solves (`slow`).
check: $(STAMP) $(CHROMIUM)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(CHECK_WORKERS) $(if $(filter 0,$(CHECK_WORKERS)),,$(DIST)) \
		-m "check or not (flight or slow)"

lint: $(STAMP)
	$(BIN)/ruff check .

replicate: $(STAMP)
	$(BIN)/swarm replicate

bench: $(STAMP)
	$(BIN)/swarm bench

clean:
	rm -rf $(VENV) out logs
