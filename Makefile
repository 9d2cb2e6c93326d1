PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint format demo bench docs clean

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

# the speed tables (issue 18), each with its machine line; BENCH_OUT=dir also keeps .txt + .json
BENCH_OUT ?=
bench_save = $(if $(BENCH_OUT),--json $(BENCH_OUT)/$(1).json | tee $(BENCH_OUT)/$(1).txt,)
bench: $(STAMP)
	$(if $(BENCH_OUT),mkdir -p $(BENCH_OUT))
	$(BIN)/python -m benchmarks.planning --sizes 1 5 --envs 1 10 --dtypes fp32 --repeats 3 $(call bench_save,planning)
	$(BIN)/python -m benchmarks.update --sizes 1 5 --threads 1 $(call bench_save,update)
	MUJOCO_GL=egl $(BIN)/python -m benchmarks.evaluate_speed --steps 100 $(call bench_save,evaluate_speed)
	MUJOCO_GL=egl $(BIN)/python -m benchmarks.train_speed --steps 30 $(call bench_save,train_speed)
	MUJOCO_GL=egl $(BIN)/python -m benchmarks.stage1_iteration $(call bench_save,stage1_iteration)
	$(BIN)/python -m benchmarks.stage2

# the docs site into site/; warnings fail it. The CLI page is generated from the parser on every
# build (scripts/cli_reference.py, an mkdocs hook), so it is regenerated here each time.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache site
