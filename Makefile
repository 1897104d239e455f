# asmcheck: two commands do everything on a fresh machine.
#   make demo   set up .venv (idempotent) and run the main job on the embedded default (simulated station)
#   make test   set up .venv (idempotent) and run the linter and the whole test suite
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint

setup:
	@ASMCHECK_VENV=$(VENV) bash tools/setup_env.sh

DEMO := out/demo

demo: setup
	$(BIN)/asmcheck info
	rm -rf $(DEMO) && mkdir -p $(DEMO)
	$(BIN)/asmcheck simulate $(DEMO)/session --seed 1 --scale 0.5 --duration 16
	$(BIN)/asmcheck analyze $(DEMO)/session --set settings.keypoints.detection_confidence=0.5
	$(BIN)/asmcheck export $(DEMO)/session --csv $(DEMO)/keypoints3d.csv
	@echo "demo: simulated session and its analysis in $(DEMO)/session (3D keypoints: $(DEMO)/keypoints3d.csv;"
	@echo "      Rerun recording: $(DEMO)/session/analysis/review.rrd, open it with: $(BIN)/asmcheck review $(DEMO)/session --serve)"

lint: setup
	$(BIN)/ruff check .

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest
