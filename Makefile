# Quick start: `make run` (install + start the app on ./data) and `make test` (install + lint, types, docs, tests).
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
CHECKED := server ml sim tests docs/hooks

.PHONY: install run worker test lint typecheck docs bench-queue clean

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

# The documentation site (docs/, mkdocs.yml); strict, so a broken link or reference fails the build.
# NO_MKDOCS_2_WARNING quiets Material's banner on every build (its end of life is 2027-05-05; Zensical follows it).
docs: install
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict -d site

# TEST_PROCESSES=N runs the suite in N processes (pytest-xdist, each test file in one of them, so its module
# fixtures are built once), then the OpenAPI fuzz tests on their own: under xdist schemathesis collapses its one test
# per API operation into a single item that fuzzes only one of them. On this 2-core machine two processes were no
# faster than one (the parallel part alone took 922 s on a quiet day; the whole suite, serially, 806-1003 s on
# earlier days), so one is the default.
TEST_PROCESSES ?= 0
FUZZ := tests/server/test_openapi_fuzz.py
test: lint typecheck docs
ifeq ($(TEST_PROCESSES),0)
	$(BIN)/pytest -q
else
	$(BIN)/pytest -q -n $(TEST_PROCESSES) --dist loadfile --ignore $(FUZZ)
	$(BIN)/pytest -q $(FUZZ)
endif

bench-queue: install
	$(BIN)/vmc bench queue

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache site
