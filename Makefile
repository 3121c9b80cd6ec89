# Every target sets itself up into .venv (torch is pinned to the CPU wheel 2.13.0).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.birl-installed

.PHONY: setup demo test test-all bench lint clean

# docstring examples run by `make test`, but for these slow (> 4 s each) modules
SLOW_DOCTESTS := --ignore=birl/inference/nuts.py --ignore=birl/inference/trpo.py \
	--ignore=birl/experiments/converge.py

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e ".[dev,sumo]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m birl demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"
	JAX_PLATFORMS=cpu MPLBACKEND=Agg $(BIN)/python -m pytest -q --doctest-modules birl $(SLOW_DOCTESTS)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/policywalk.py
	$(BIN)/python benchmarks/ile_quick.py
	$(BIN)/python benchmarks/trpo.py
	$(BIN)/python benchmarks/highway_loader.py
	$(BIN)/python benchmarks/highway.py
	$(BIN)/python benchmarks/sweep.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check birl tests benchmarks

clean:
	rm -rf $(VENV) reports/demo .pytest_cache
