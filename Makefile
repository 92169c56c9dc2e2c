# Two commands: `make demo` (the whole pipeline on the embedded default) and `make test`.
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint bench clean
setup:
	@bash scripts/setup.sh

demo: setup
	$(BIN)/innovcnn run pipelines/demo.yaml

test: setup
	$(BIN)/python -m pytest -q -ra tests

lint: setup
	$(BIN)/ruff check datagen innovcnn tests bench scripts
	$(BIN)/mypy datagen innovcnn

bench: setup
	$(BIN)/python bench/generate_throughput.py

clean:
	rm -rf out runs .pytest_cache
