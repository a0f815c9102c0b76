# roadstream: `make demo` runs the main job, `make test` runs the tests.
# Both create the virtual environment in .venv when it is missing (torch 2.13.0 CPU first).
# Every dependency is pinned by constraints.txt, so a fresh machine gets what CI tested.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP_VERSION := 26.3.1
STAMP := $(VENV)/.roadstream-installed

.PHONY: demo test lint venv web system-deps bench reproduce population fuzz soak soak-long constraints clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q pip==$(PIP_VERSION)
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[test,train,dask,lint,postgres]'
	$(PY) -m roadstream warmup  # numba's disk cache filled once here: a first run then starts in seconds
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m roadstream run config/live.yaml --fast
	$(PY) -m roadstream report out/demo.mcap --out out/report
	@echo "wrote out/demo.mcap (inputs, truth, estimates, segments; open it in Foxglove) and out/report/ (metrics.md, PNGs);"
	@echo "published on Zenoh at tcp/127.0.0.1:7447 under roadstream/@v1/vehicle/demo-car/** while it ran"

# Debian packages the tests drive (a real browser for the web map, a PostgreSQL server for the
# shared map store); installed when missing and this user may (root), else those tests skip and say why.
system-deps:
	@missing=""; command -v chromium >/dev/null || missing="$$missing chromium"; \
	  ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || missing="$$missing postgresql"; \
	  if [ -n "$$missing" ]; then \
	    if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	      echo "installing$$missing (Debian packages)"; \
	      (apt-get install -y -q --no-install-recommends $$missing >/dev/null 2>&1 || \
	       (apt-get update -q >/dev/null && apt-get install -y -q --no-install-recommends $$missing >/dev/null) || \
	       echo "note: apt-get could not install$$missing: those tests will skip"); \
	    else echo "note:$$missing not installed (needs root): the browser and PostgreSQL tests will skip"; fi; \
	  fi

# The web map's Leaflet, from the npm registry (web/package-lock.json) into the package's static folder.
web: $(STAMP)
	$(PY) tools/build_web.py

# two test processes (pytest-xdist; whole files per process, so module fixtures run once): the suite is
# CPU-bound and CI has 2 cores. TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= 2

test: $(STAMP) system-deps web
	$(PY) -m pytest $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

lint: $(STAMP)
	$(VENV)/bin/ruff check roadstream plugins tools tests
	$(VENV)/bin/mypy

bench: $(STAMP)
	$(PY) tools/bench.py --out docs/BENCHMARKS.md

reproduce: $(STAMP)
	$(PY) tools/reproduce_paper.py

# the population evaluation on an independent truth path (docs/POPULATION.md; ~1 h on 2 cores)
population: $(STAMP)
	$(PY) tools/evaluate_population.py --cars 50 --workers 2 --out docs/POPULATION.md --json docs/population.json

# a short fuzz run of every decoder (hypothesis-driven, time-bounded)
fuzz: $(STAMP)
	$(PY) tools/fuzz.py --seconds 60

# the live graph and a 20-vehicle fleet in fast mode: memory, queues, counts (docs/RELIABILITY.md)
soak: $(STAMP)
	$(PY) tools/soak.py --minutes 1

soak-long: $(STAMP)
	$(PY) tools/soak.py --minutes 30

# Regenerate constraints.txt from the current environment (after a dependency change).
constraints: $(STAMP)
	( echo "# Every dependency pinned to what CI tested (pip freeze of .venv); the Makefile installs with -c constraints.txt."; \
	  echo "# Regenerate: make constraints (after changing pyproject.toml's dependencies)."; \
	  $(PY) -m pip freeze --exclude-editable | grep -v '^-e' | sed 's/^torch==\(.*\)+cpu$$/torch==\1/' ) > constraints.txt.new
	mv constraints.txt.new constraints.txt

clean:
	rm -rf out .pytest_cache
