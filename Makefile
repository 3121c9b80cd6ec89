# Every target sets itself up into .venv (torch is pinned to the CPU wheel 2.13.0).
PY ?= python3
# PyTorch's CPU wheels come from its own index: on a machine without a local CPU wheel, run
#   make setup TORCH_INDEX=https://download.pytorch.org/whl/cpu
# (plain PyPI gives the default build, with CUDA libraries on Linux). Left empty, pip uses
# its configured indexes and find-links (here: a local torch-2.13.0+cpu wheel).
TORCH_INDEX ?=
TORCH_PIP_INDEX := $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX),)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.birl-installed

.PHONY: setup demo test test-all bench lint notebooks clean

# docstring examples run by `make test`, but for these slow (> 4 s each) modules
SLOW_DOCTESTS := --ignore=birl/inference/nuts.py --ignore=birl/inference/solvers/trpo.py \
	--ignore=birl/experiments/converge.py

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0 $(TORCH_PIP_INDEX)
	$(BIN)/python -m pip install -q -e ".[all,dev]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m birl demo

# test files run on TEST_WORKERS processes (pytest-xdist; a file's tests stay on one worker, so
# its module fixtures are built once); TEST_WORKERS=0 runs them in this process.
TEST_WORKERS ?= 2
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" $(XDIST) --durations=15
	JAX_PLATFORMS=cpu MPLBACKEND=Agg $(BIN)/python -m pytest -q --doctest-modules birl $(SLOW_DOCTESTS)
	$(BIN)/python -m pytest -q -m slow $(XDIST) --durations=15

# every notebook through nbconvert; the executed copies go to build/notebooks (the tracked
# files stay without outputs). QUICK=1: the tiny sizes of the tests (BIRL_NOTEBOOK_QUICK).
notebooks: $(STAMP)
	BIRL_NOTEBOOK_QUICK=$(if $(filter 1,$(QUICK)),1,0) $(BIN)/jupyter nbconvert --to notebook --execute \
		--output-dir build/notebooks notebooks/*.ipynb

bench: $(STAMP)
	$(BIN)/python benchmarks/policywalk.py
	$(BIN)/python benchmarks/chains.py
	$(BIN)/python benchmarks/ile_quick.py
	$(BIN)/python benchmarks/trpo.py
	$(BIN)/python benchmarks/trpo_jacobian.py
	$(BIN)/python benchmarks/highway_loader.py
	$(BIN)/python benchmarks/highway.py
	$(BIN)/python benchmarks/sweep.py
	$(BIN)/python benchmarks/ess.py
	$(BIN)/python benchmarks/ess_nuts.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check birl tests benchmarks

clean:
	rm -rf $(VENV) reports/demo build/notebooks .pytest_cache
