# Two commands set up everything on a fresh machine: `make train` and `make test`.
# TORCH_SPEC is the torch wheel installed before the project; CUDA users override it, e.g.
#   make test TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: install train test lint format bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH_SPEC)
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

train: install
	$(BIN)/python -m trainers.train

test: install lint
	MPLBACKEND=Agg $(BIN)/python -m pytest $(PYTEST_ARGS)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

# PASSIVE: idle OpenMP threads sleep instead of spinning (spinning threads steal a shared 2-core machine);
# the malloc thresholds keep freed buffers in the heap, so large batches don't fault in fresh pages every call.
# Both apply to every library measured in the same run.
BENCH_ENV := OMP_WAIT_POLICY=PASSIVE MALLOC_MMAP_THRESHOLD_=4294967296 MALLOC_TRIM_THRESHOLD_=4294967296

bench: install
	$(BENCH_ENV) $(BIN)/python benchmarks/bench_primitives.py
	$(BENCH_ENV) $(BIN)/python benchmarks/bench_env.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
