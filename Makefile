# Quickstart targets. `make demo` and `make test` each set up the virtual environment first.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev,models]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/geosem demo

lint: $(STAMP)
	$(BIN)/ruff check geosem devices tests launch

test: $(STAMP) lint
	$(BIN)/python -m pytest -q tests

clean:
	rm -rf $(VENV) runs data_cache
