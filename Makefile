# roadstream: `make demo` runs the main job, `make test` runs the tests.
# Both create the virtual environment in .venv when it is missing (torch 2.13.0 CPU first).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.roadstream-installed

.PHONY: demo test venv bench reproduce clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,train,dask]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m roadstream run config/live.yaml --fast
	$(PY) -m roadstream report out/demo.mcap --out out/report
	@echo "wrote out/demo.mcap (inputs, truth, estimates, segments; open it in Foxglove) and out/report/ (metrics.md, PNGs);"
	@echo "published on Zenoh at tcp/127.0.0.1:7447 under roadstream/@v1/vehicle/demo-car/** while it ran"

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) tools/bench.py

reproduce: $(STAMP)
	$(PY) tools/reproduce_paper.py

clean:
	rm -rf out .pytest_cache
