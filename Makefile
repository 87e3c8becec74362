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

# The whole pipeline on small embedded defaults: collect -> imitate (+ closed-loop eval) -> PPO fine-tune
# (+ eval) -> before/after table. A re-run reuses the collected episodes in $(OUT)/data.
demo: $(STAMP)
	$(BIN)/d2p-rl collect --config demo --out $(OUT)/data $(if $(wildcard $(OUT)/data/manifest.json),--resume,)
	$(BIN)/d2p-rl imitate --config demo --data $(OUT)/data --out $(OUT)/imitate
	$(BIN)/d2p-rl finetune --algo ppo --config demo --checkpoint $(OUT)/imitate/best.pt --out $(OUT)/finetune
	$(BIN)/d2p-rl evaluate --checkpoint $(OUT)/finetune/best.pt --out $(OUT)/eval_finetuned
	$(BIN)/d2p-rl evaluate --policy expert --out $(OUT)/eval_expert
	$(BIN)/d2p-rl render --out $(OUT)/render
	$(BIN)/python -m d2p_rl.report expert=$(OUT)/eval_expert/summary.json \
		imitation=$(OUT)/imitate/eval/summary.json finetuned=$(OUT)/eval_finetuned/summary.json \
		--out $(OUT)/before_after.md
	@echo "demo outputs in $(OUT)/ (before/after table: $(OUT)/before_after.md)"

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) runs build dist *.egg-info
