# Quick start: `make run` (the main job on the built-in defaults), `make test` (the whole suite).
VENV ?= .venv
PF := $(VENV)/bin/pathfinder
OUT ?= out/fly

.PHONY: setup run test lint bench clean

setup:
	@scripts/bootstrap.sh

run: setup
	$(PF) fly --out $(OUT)

test: setup
	PYOPENGL_PLATFORM=egl $(VENV)/bin/python -m pytest -n 2 -q --durations=15

lint: setup
	$(VENV)/bin/ruff check flight perception sim missions tests

bench: setup
	$(PF) bench sim --json

clean:
	rm -rf out .pytest_cache
