# Two commands: `make demo` and `make test`. Both bootstrap .venv from plain python3.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench bench-smoke lint clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev,plots]"
	touch $(STAMP)

demo: $(STAMP)
	bash pipelines/demo.sh

test: $(STAMP)
	$(BIN)/python -m pytest
	VIFUSE_BENCH_SMOKE=1 $(BIN)/python -m pytest -m benchmark benchmarks

bench: $(STAMP)
	$(BIN)/python -m pytest -m benchmark -p no:cacheprovider benchmarks

bench-smoke: $(STAMP)
	VIFUSE_BENCH_SMOKE=1 $(BIN)/python -m pytest -m benchmark benchmarks

lint: $(STAMP)
	$(BIN)/ruff check vifuse_cli tests benchmarks

clean:
	rm -rf $(VENV) demo_out
