# Two entry points (README quick start): `make demo` runs the main job, `make test` the test suite.
# Both create the virtual environment and install everything on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
OUT ?= runs/demo

.PHONY: install demo test lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# The CPU wheel first: pyproject's torch range then installs nothing more (no CUDA download).
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e ".[dev,video]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/d2p-rl bench env --config smoke --out $(OUT)/bench_env.json
	$(BIN)/d2p-rl render --out $(OUT)/render
	@echo "demo outputs in $(OUT)/"

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) runs build dist *.egg-info
