# asmcheck: two commands do everything on a fresh machine.
#   make demo   set up .venv (idempotent) and run the main job on the embedded default (simulated station): asmcheck demo
#   make test   set up .venv (idempotent) and run the linter and the whole test suite
# and, while working on the code:
#   make test-fast  the linter and the tests not marked slow (under 2 minutes on a 2-core x86 CPU)
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test test-fast lint

setup:
	@ASMCHECK_VENV=$(VENV) bash tools/setup_env.sh

DEMO := out/demo

demo: setup
	$(BIN)/asmcheck demo --out $(DEMO)

lint: setup
	$(BIN)/ruff check .

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

test-fast: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "not slow"
