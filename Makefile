# The two set-up commands of the README: `make test` and `make demo`.
# Both create .venv if missing and install the project with its dev extras.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-slow lint typecheck demo toy-protocol proto clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Reinstall whenever pyproject.toml changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

test: $(STAMP) lint typecheck
	$(BIN)/python -m pytest -q --durations=15

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

# The main job on embedded defaults: local Ray, embedded teacher server, SQLite.
demo: $(STAMP)
	$(BIN)/classroom run --preset quickstart --out results/quickstart

# The paper's Table 1 at toy scale on Ray (15 conditions x 30 seeds, 2.7M episodes: 26 to
# 85 minutes on 2 cores, by CPU; README "toy-paper against the paper"); the report (results/toy-paper/report.md, figures/) is
# written at the end.
.PHONY: paper-toy
paper-toy: $(STAMP)
	$(BIN)/classroom run --preset toy-paper --out results/toy-paper

# The paper's protocol at toy scale, in-process (see README "The toy protocol").
toy-protocol: $(STAMP)
	$(BIN)/python benchmarks/toy_teachers.py

# Regenerate the gRPC code from proto/ (a test fails if the committed code drifts).
proto: $(STAMP)
	PYTHON=$(CURDIR)/$(BIN)/python proto/generate.sh

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
