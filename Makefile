# batloc: `make demo` runs the pipeline on a simulated module, `make test` runs the tests.
# Both do their own set-up (scripts/setup.sh) on a fresh machine. `make test-fast` leaves out the
# tests marked slow; `make lint` runs ruff (rules in pyproject.toml).
VENV   := .venv
STAMP  := $(VENV)/.installed
BATLOC := $(VENV)/bin/batloc
PY     := $(VENV)/bin/python

.PHONY: setup demo test test-fast lint bench clean

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(BATLOC) demo --out out/demo

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -n 2 -q

test-fast: $(STAMP)
	$(PY) -m pytest -n 2 -q -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) -m pip install -q -e ".[bench]" || echo "bench: some peers did not install; their rows will say why"
	$(PY) bench/run_all.py

clean:
	rm -rf out build *.egg-info
