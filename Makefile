# Two entry points on a fresh machine (see README): `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install browsers demo demo-volume test lint lock clean

$(STAMP): requirements.lock requirements-dev.lock pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --require-hashes -r requirements.lock
	$(BIN)/pip install --quiet -r requirements-dev.lock
	$(BIN)/pip install --quiet --no-deps -e .
	touch $(STAMP)

# Tools the contract tests run (tests/test_openapi_lint.py, tests/test_generated_client.py),
# each pinned in its own lock file and installed once per change of it.
LINT_DIR := tools/openapi-lint
NPM_STAMP := $(LINT_DIR)/node_modules/.installed
GEN_DIR := tools/openapi-client
GEN_STAMP := $(GEN_DIR)/.venv/.installed

$(NPM_STAMP): $(LINT_DIR)/package.json $(LINT_DIR)/package-lock.json
	@if command -v npm >/dev/null; then \
	  cd $(LINT_DIR) && npm ci --no-audit --no-fund --loglevel=error >/dev/null && touch node_modules/.installed; \
	else echo "note: npm not found; the OpenAPI lint test will be skipped"; fi

$(GEN_STAMP): $(GEN_DIR)/requirements.lock
	test -x $(GEN_DIR)/.venv/bin/python || $(PYTHON) -m venv $(GEN_DIR)/.venv
	$(GEN_DIR)/.venv/bin/pip install --quiet -r $(GEN_DIR)/requirements.lock
	touch $(GEN_STAMP)

install: $(STAMP) $(NPM_STAMP) $(GEN_STAMP)

## Debian's Chromium + ChromeDriver for the viewer's browser tests (best effort: root + apt only).
browsers:
	@test -x /usr/bin/chromium -a -x /usr/bin/chromedriver \
	  || { test "$$(id -u)" = 0 && command -v apt-get >/dev/null \
	       && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null; } \
	  || echo "note: chromium not installed; browser tests will be skipped"

## Main job: the whole stack on an embedded Redis, planning the bundled example over HTTP.
demo: $(STAMP)
	$(BIN)/capstan demo

## The lung phantom from its NIfTI label volume and Slicer markups; writes the best needle as
## a markups curve (lung-volume-best.mrk.json).
demo-volume: $(STAMP)
	$(BIN)/capstan demo --from-volume --out lung-volume-best.mrk.json

## Installs, lints (ruff + mypy) and runs the whole test suite, two test files at a time (what CI
## runs through .ci/run).
test: install browsers lint
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .
	$(BIN)/mypy

## Regenerates requirements.lock (every run-time package pinned, with its hashes) from
## pyproject.toml; pins already in the lock are kept. See tools/lock.py. Needs the venv's
## pip-tools only (not an up-to-date install: the lock may be what is out of date).
lock:
	$(BIN)/python tools/lock.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
