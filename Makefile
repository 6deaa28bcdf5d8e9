# Two commands do everything on a fresh machine:
#   make serve   set up .venv and start the studio on the shipped memory and first example scene
#   make test    set up .venv (+ dev tools, Chromium) and run lint, type check and the whole suite
.PHONY: serve test lint typecheck pytest bench mutate setup setup-dev clean

VENV := .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8080
SCENE ?= examples/scenes/mug_and_bowl

setup:
	@tools/bootstrap.sh run

setup-dev:
	@tools/bootstrap.sh dev

serve: setup
	$(BIN)/grim-studio serve --memory memory_store --scene $(SCENE) --host $(HOST) --port $(PORT)

lint: setup-dev
	$(BIN)/ruff check grim grim_studio tests benchmarks examples tools
	$(BIN)/ruff format --check grim grim_studio tests benchmarks examples tools

typecheck: setup-dev
	$(BIN)/mypy grim grim_studio

pytest: setup-dev
	$(BIN)/python -m pytest

# pytest's last line is "skipped: N" (tests/conftest.py); with GRIM_REQUIRE_ALL=1 (.ci/run)
# any skip is a failure instead.
test: setup-dev
	$(BIN)/ruff check grim grim_studio tests benchmarks examples tools
	$(BIN)/ruff format --check grim grim_studio tests benchmarks examples tools
	$(BIN)/mypy grim grim_studio
	$(BIN)/python -m pytest -rs

bench: setup-dev
	set -e; for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b; done

mutate: setup-dev
	$(BIN)/python tools/mutate.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
