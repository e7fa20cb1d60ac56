# fairway: two commands set everything up on a fresh machine.
#   make demo   - a live local fleet on a built-in course (COURSE=default|crescent-hill; creates .venv when missing)
#   make test   - the whole test suite                      (creates .venv when missing)
#   make bench  - benchmarks, written to docs/benchmarks.md
#   make screenshots - pictures of the rider page, the live view and a recording, into docs/images (Debian's chromium)
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.installed-bench
# The planner's numba kernels compiled into their on-disk cache:
KERNELS_STAMP := $(VENV)/.kernels
# fairway's own modules compiled to bytecode (pip does it for an installed package; an editable install under
# PYTHONDONTWRITEBYTECODE=1, as deploy/systemd and many shells set it, would compile them at every start):
BYTECODE_STAMP := $(VENV)/.bytecode
SOURCES := $(wildcard planner/*.py schemas/*.py dispatcher/*.py dispatcher/web/*.py cart_agent/*.py)
# rerun's viewer sends usage analytics unless its config says no (it does not read RERUN_ANALYTICS): keep its
# config inside the venv, switched off there by `rerun analytics disable` (see dispatcher/viewer.py).
# The planner's table cache of what make runs (tests, demo, benchmarks) lives in the venv too, not in ~/.cache.
export XDG_CONFIG_HOME := $(CURDIR)/$(VENV)/xdg
export FAIRWAY_CACHE ?= $(CURDIR)/$(VENV)/cache

COURSE ?= default
DEMO_ARGS ?= --carts 6 --rides 30 --speedup 10 --rrd demo.rrd

.PHONY: demo test unit integration bench lint courses clean venv browser screenshots screenshots-web screenshots-viewer

venv: $(STAMP) $(KERNELS_STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || { echo "creating $(VENV) with $(PYTHON)"; $(PYTHON) -m venv $(VENV); }
	@$(PY) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "fairway needs Python >= 3.11; set PYTHON=/path/to/python3.11"; exit 1; }
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[viz,web,test]'
	@mkdir -p $(VENV)/xdg
	@CI=1 $(VENV)/bin/rerun analytics disable > /dev/null
	@touch $(STAMP)

# Compile the numba kernels once (a process then loads them in milliseconds); again whenever the planner changes.
# (The bytecode is order-only: a changed dispatcher module recompiles its bytecode, not the kernels.)
$(KERNELS_STAMP): $(STAMP) $(wildcard planner/*.py) | $(BYTECODE_STAMP)
	$(PY) -m planner.warm
	@touch $(KERNELS_STAMP)

$(BYTECODE_STAMP): $(STAMP) $(SOURCES)
	@$(PY) -m compileall -q planner schemas dispatcher cart_agent
	@touch $(BYTECODE_STAMP)

$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[viz,web,test,bench]'
	@touch $(BENCH_STAMP)

demo: $(STAMP) $(KERNELS_STAMP)
	@echo "The rider page is served while the demo runs: watch for 'rider page: http://127.0.0.1:PORT/' below."
	$(VENV)/bin/fleet-demo $(DEMO_ARGS) --course $(COURSE)
	@echo
	@echo "Watch the recording with:  $(VENV)/bin/fleet-view demo.rrd"
	@echo "  (the rerun viewer with its usage analytics off and its servers on 127.0.0.1 only:"
	@echo "   CI=1 XDG_CONFIG_HOME=$(VENV)/xdg $(VENV)/bin/rerun --bind 127.0.0.1 --port auto demo.rrd)"

test: $(STAMP) $(KERNELS_STAMP) browser
	$(PY) -m ruff check .
	$(PY) -m pytest tests/unit tests/integration

unit: $(STAMP) $(KERNELS_STAMP)
	$(PY) -m pytest tests/unit

integration: $(STAMP) $(KERNELS_STAMP) browser
	$(PY) -m pytest tests/integration

# Debian's chromium for the rider page's browser tests (installed where possible, else they are skipped).
browser:
	@sh tests/ensure-chromium.sh

# Regenerate the screenshots in docs/images: the rider page's (phone and kiosk, from the browser tests) and the
# rerun viewer's (live view and a recording, through the web viewer; several minutes on a software renderer).
screenshots: screenshots-web screenshots-viewer

screenshots-web: $(STAMP) $(KERNELS_STAMP) browser
	FAIRWAY_SCREENSHOTS=1 $(PY) -m pytest tests/integration/test_web.py -k "arrival or kiosk"

bench: $(BENCH_STAMP) $(KERNELS_STAMP)
	$(PY) -m bench.run

screenshots-viewer: $(STAMP) $(KERNELS_STAMP) browser
	@test -x /usr/bin/chromium || { echo "make screenshots needs Debian's chromium: apt-get install chromium"; exit 2; }
	$(PY) docs/screenshots.py --out docs/images

lint: $(STAMP)
	$(PY) -m ruff check .

# Regenerate the built-in courses (deterministic; the result is committed as package data): the generated ones,
# and crescent-hill imported from its OpenStreetMap extract (planner/data/osm).
courses: $(STAMP)
	$(PY) -m planner.generator --out planner/data

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
