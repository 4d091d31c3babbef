# Two commands for a new user: `make run` (the main job on the built-in default data) and
# `make test`. Both create .venv on first use. torch is installed explicitly first, pinned to the
# CPU build that lies on this machine's disk, so pip never resolves a (CUDA) torch on its own.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.sddt-installed
TORCH  ?= torch==2.13.0
# test processes (pytest-xdist; `auto`: one per core), each on one torch thread (tests/conftest.py)
TEST_WORKERS ?= auto

.PHONY: setup run test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	$(BIN)/python -c "import torch, numpy, mcap, cv2, rerun, safetensors; print('environment ready: torch', torch.__version__)"
	touch $(STAMP)

RUN    ?= runs/default
DATASET = $(RUN)/stages/data/out/dataset

# The main job on the built-in default data: `sddt pipeline` regenerates the embedded default drive
# logs from their seed and builds the dataset, trains the teacher, distils the student, quantizes it
# (INT8 / FP16, calibrated on the DDIM-15 loop), exports the deployable, records teacher, student and
# deployable on a test log (rerun .rrd, BEV PNGs), validates it against the teacher (fidelity with
# worst-case renders, per-stage latency on this host and predicted on Jetson Orin) and runs the release
# gates; every stage is cached in $(RUN) and a killed run resumes. Then the deployable plans over
# one held-out log (an MCAP that opens in Foxglove).
# The pipeline's exit code is kept: 1 (a release gate failed) still plans over the log, then exits 1.
run: $(STAMP)
	$(BIN)/sddt pipeline --out $(RUN); rc=$$?; [ $$rc -le 1 ] || exit $$rc; \
	$(BIN)/sddt plan --artifact $(RUN)/deployable --log $$($(BIN)/python -c "import json; d = '$(RUN)/stages/data/out'; m = json.load(open(d + '/dataset/manifest.json')); print(d + '/logs/' + next(s['file'] for s in m['sources'] if s['split'] == 'test'))") --style aggressive --out $(RUN)/plans_aggressive.mcap --quiet || exit $$?; \
	exit $$rc

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(BIN)/python bench/bench_pipeline.py --preset smoke
	$(BIN)/python bench/bench_synth.py
	$(BIN)/python bench/bench_loader.py
	$(BIN)/python bench/bench_teacher.py train --data $(DATASET)
	$(BIN)/python bench/bench_teacher.py plan --model $(RUN)/stages/teacher/out/model --data $(DATASET)
	$(BIN)/python bench/bench_teacher.py memory
	$(BIN)/python bench/bench_student.py --teacher $(RUN)/stages/teacher/out/model --student $(RUN)/stages/distill/out/model --data $(DATASET)
	$(BIN)/python bench/bench_quant.py --artifact $(RUN)/deployable --student $(RUN)/stages/distill/out/model --teacher $(RUN)/stages/teacher/out/model --data $(DATASET)

clean:
	rm -rf $(VENV) data runs .pytest_cache .hypothesis
