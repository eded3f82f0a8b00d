PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# torch is pinned by the constraints file in the same pip command as the package: order matters.
$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/python -m pip install -q -c constraints.txt torch==2.13.0 -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/rfe demo --out runs/demo --force  # --force replaces only an earlier demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q -n auto --maxprocesses=4 --dist loadgroup  # xdist_group: tests that share a fit

lint: $(STAMP)
	$(BIN)/ruff check .

# bench_peers.py needs the peers extra and a trained run: run it by hand (see its docstring)
bench: $(STAMP)
	for f in benchmarks/bench_*.py; do [ $$f = benchmarks/bench_peers.py ] || $(BIN)/python $$f; done

clean:
	rm -rf $(VENV) runs build *.egg-info
