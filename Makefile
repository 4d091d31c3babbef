# Two commands for a new user: `make run` (the main job on the built-in default data) and
# `make test`. Both create .venv on first use. torch is installed explicitly first, pinned to the
# CPU build that lies on this machine's disk, so pip never resolves a (CUDA) torch on its own.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.sddt-installed
TORCH  ?= torch==2.13.0
DATA   ?= data/default

.PHONY: setup run test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	$(BIN)/python -c "import torch, numpy, mcap, cv2, rerun; print('environment ready: torch', torch.__version__)"
	touch $(STAMP)

# The main job on the built-in default data: regenerate the embedded default drive logs from their
# seed, then build the training dataset from them.
run: $(STAMP)
	$(BIN)/sddt data synth --out $(DATA)/logs
	$(BIN)/sddt data build $(DATA)/logs --out $(DATA)/dataset

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python bench/bench_synth.py
	$(BIN)/python bench/bench_loader.py

clean:
	rm -rf $(VENV) data runs .pytest_cache .hypothesis
