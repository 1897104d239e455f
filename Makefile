# asmcheck: two commands do everything on a fresh machine.
#   make demo   set up .venv (idempotent) and run the main job on the embedded default (simulated station): asmcheck demo
#   make test   set up .venv (idempotent) and run the linter and the whole test suite
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint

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
