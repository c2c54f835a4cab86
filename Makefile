# Two commands are all anyone types: `make demo` (the main job) and `make test`.
# Each first sets up what it needs (virtual environment, packages, detector model),
# idempotently: a second run does nothing that is already done.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
SARBOT := $(VENV)/bin/sarbot
STAMP := $(VENV)/.sarbot-installed
MODEL_STAMP := $(VENV)/.sarbot-models

.PHONY: setup models demo test lint bench clean lock

# The locks pin every package, with hashes (uv): requirements.lock what the services need (the
# Dockerfile installs it), requirements-dev.lock that and the test and lint tools (set-up).
# After changing pyproject.toml's dependencies, run `make lock` and commit both files.
UV_COMPILE := $(VENV)/bin/uv pip compile pyproject.toml --generate-hashes --universal --python-version 3.11 -q

setup: $(STAMP)

$(STAMP): pyproject.toml requirements-dev.lock
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --require-hashes -r requirements-dev.lock
	$(PY) -m pip install -q --no-deps -e .
	@touch $@

lock: setup
	$(UV_COMPILE) -o requirements.lock
	$(UV_COMPILE) --extra dev -o requirements-dev.lock

models: $(MODEL_STAMP)

$(MODEL_STAMP): $(STAMP)
	$(SARBOT) models install
	@touch $@

demo: setup models
	$(SARBOT) demo

# pytest exits 5 when it collected no test: that is not a failure of the suite.
test: setup models
	$(PY) -m pytest -q -ra $(PYTEST_ARGS); rc=$$?; if [ $$rc -eq 5 ]; then rc=0; fi; exit $$rc

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy common services bench evaluation

bench: setup models
	@for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
