# Every install step lives here. `make serve` and `make test` set up .venv on first use.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
TORCH := torch==2.13.0

.PHONY: setup serve test lint format bench browser-deps clean

$(BIN)/llmi3d: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[dev,bench]'
	touch $(BIN)/llmi3d

setup: $(BIN)/llmi3d

serve: setup
	$(BIN)/llmi3d serve

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: setup
	$(BIN)/python bench/iou3d.py
	$(BIN)/python bench/model_forward.py
	$(BIN)/python bench/batching.py

# Headless Chromium for the browser demo test (Debian packages).
browser-deps:
	command -v chromium >/dev/null && command -v chromedriver >/dev/null || \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver)

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
