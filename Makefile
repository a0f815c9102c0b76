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
	$(PY) -m pip install -q -e '.[test,train]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m roadstream simulate --scenario P2 --seed 1 --out out/demo.mcap
	$(PY) -m roadstream report out/demo.mcap --out out/report

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) tools/bench.py

reproduce: $(STAMP)
	$(PY) tools/reproduce_paper.py

clean:
	rm -rf out .pytest_cache
