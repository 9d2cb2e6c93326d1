PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint format demo bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	MUJOCO_GL=egl $(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks scripts
	$(BIN)/ruff format --check src tests benchmarks scripts

format: $(STAMP)
	$(BIN)/ruff format src tests benchmarks scripts
	$(BIN)/ruff check --fix src tests benchmarks scripts

demo: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m swaap.demo --config configs/demo.yaml

bench: $(STAMP)
	$(BIN)/python -m benchmarks.planning
	$(BIN)/python -m benchmarks.update
	$(BIN)/python -m benchmarks.stage2

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
