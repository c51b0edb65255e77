# Quickstart targets. Every target sets up the virtual environment first. Arguments go in ARGS:
#   make demo ARGS='--budget-min 60'          make train ARGS='--config tiny train.lr=3e-4'
#   make eval ARGS='--checkpoint runs/tiny --split test'    make study ARGS='--config study_smoke'
#   make geosem ARGS='env'   (any subcommand)   make tensorboard [LOGDIR=runs/demo]
# (or `source .venv/bin/activate` once and type the commands: geosem, tensorboard, launch/launch.sh)
# torch is installed on its own first, from your pip's index (PyPI's default Linux torch is the
# CUDA build, a few GB of nvidia-* wheels). For the CPU build:
#   make demo TORCH_INDEX='--index-url https://download.pytorch.org/whl/cpu'
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
ARGS ?=
LOGDIR ?= runs
# CPU threads of `make demo` (intra-op, OpenMP, MKL): the thread count changes the float rounding,
# so the demo's table repeats bit for bit at the same THREADS on the same machine (docs/training.md)
THREADS ?= 2

.PHONY: setup demo train eval study geosem tensorboard test test-fast lint clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q '$(TORCH)' $(TORCH_INDEX)
	$(BIN)/pip install -q -e '.[dev,models]'
	# deepspeed is an sdist that imports torch to build: without build isolation it installs in seconds
	DS_BUILD_OPS=0 $(BIN)/pip install -q --no-build-isolation 'deepspeed>=0.20.3,<0.21' || echo 'deepspeed not installed: its smoke test is skipped'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	OMP_NUM_THREADS=$(THREADS) MKL_NUM_THREADS=$(THREADS) $(BIN)/geosem demo $(ARGS) run.threads=$(THREADS)

train: $(STAMP)
	$(BIN)/geosem train $(ARGS)

eval: $(STAMP)
	$(BIN)/geosem eval $(ARGS)

study: $(STAMP)
	$(BIN)/geosem study $(ARGS)

geosem: $(STAMP)
	$(BIN)/geosem $(ARGS)

tensorboard: $(STAMP)
	$(BIN)/tensorboard --logdir $(LOGDIR) $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check geosem devices tests launch

# the full suite (what CI runs)
test: $(STAMP) lint
	$(BIN)/python -m pytest -q tests

# the quick subset: the tests marked slow (end-to-end runs, subprocesses, installs) left out
test-fast: $(STAMP) lint
	$(BIN)/python -m pytest -q -m "not slow" tests

# the environment and the regenerable data caches; never runs/ (checkpoints of real trainings)
clean:
	rm -rf $(VENV) data_cache
