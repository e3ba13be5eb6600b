# Quick start: `make run` (install + start the app on ./data) and `make test` (install + lint, types, tests).
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
CHECKED := server ml sim tests migrations/env.py

.PHONY: install run worker test lint typecheck bench-queue clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

run: install
	$(BIN)/vmc serve

worker: install
	$(BIN)/vmc worker

lint: install
	$(BIN)/ruff check $(CHECKED)
	$(BIN)/ruff format --check $(CHECKED)

typecheck: install
	$(BIN)/mypy server ml sim tests

test: lint typecheck
	$(BIN)/pytest -q

bench-queue: install
	$(BIN)/vmc bench queue

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
