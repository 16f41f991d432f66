# The two commands a new user needs: `make run` and `make test`.
# Everything installs into .venv with pip (torch comes from the machine's own wheels).

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
NPM_STAMP := node_modules/.installed-stamp
HOST ?= 127.0.0.1
PORT ?= 8000
# Test processes for the full suite (pytest-xdist); each test file runs in one of them.
PYTEST_WORKERS ?= 2

.PHONY: install run test test-fast lint jslint jstest typecheck pytest clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip 2>&1 | grep -v 'is ignored' || true
	$(BIN)/python -m pip install --quiet -e '.[service,dev]' 2>&1 | grep -v 'is ignored' || true
	$(BIN)/python -c "import torch, torchvision, app, ml, worker"
	touch $(STAMP)

install: $(STAMP)

# The JavaScript linter (Biome, pinned in package-lock.json) for frontend/js.
$(NPM_STAMP): package.json package-lock.json
	npm ci --no-audit --no-fund --silent
	touch $(NPM_STAMP)

jslint: $(NPM_STAMP)
	npx --no-install biome lint

# Unit tests of the web UI's pure modules (state and decisions without DOM), on Node's
# built-in test runner: no packages needed.
jstest:
	node --test tests/frontend/js/

run: install
	$(BIN)/seagrass serve --host $(HOST) --port $(PORT)

lint: install jslint
	$(BIN)/ruff check app worker ml tests bench
	$(BIN)/ruff format --check app worker ml tests bench

typecheck: install
	$(BIN)/mypy app worker ml bench

pytest: install
	bash tests/ensure_services.sh
	bash tests/ensure_chromium.sh
	bash tests/ensure_axe.sh
	bash tests/ensure_docker_compose.sh
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadfile

test: lint typecheck jstest pytest

# The inner loop: no browser, no end-to-end training, SQLite only (a few minutes).
test-fast: install jstest
	$(BIN)/ruff check app worker ml tests bench
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) -m "not browser and not slow and not postgres"

clean:
	rm -rf $(VENV) node_modules .mypy_cache .ruff_cache .pytest_cache
