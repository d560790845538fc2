# exolab developer commands. `make help` lists them.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.DEFAULT_GOAL := help
.PHONY: help setup test lint bench demo clean

help:  ## list the targets
	@grep -E '^[a-z]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-8s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)  ## create .venv and install exolab with dev tools (quick when nothing changed)

test: setup  ## run the test suite
	$(BIN)/pytest -q

lint: setup  ## ruff and the import contracts
	$(BIN)/ruff check .
	$(BIN)/lint-imports

bench: setup  ## run the benchmarks and print each figure beside its target
	$(BIN)/python -m benchmarks.run

demo: setup  ## the main job: a full simulated stance session, recorded and looked at
	$(BIN)/python -m runtime.demo

clean:  ## remove the venv and caches
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
