# Two entry points: `make demo` (the synthetic end-to-end demo) and `make test`.
# Both create .venv on first use; nothing has to be installed by hand.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO_DIR ?= demo_out

.PHONY: demo test venv clean bench quick-data quick-train bench-train bench-input docs paper-smoke

# pyproject.toml declares compatible ranges; constraints.txt holds the exact set the tests ran with.
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	$(PY) -m fsg_jax.native  # compiles the native 3x3 convolutions (or says why not; XLA's are used then)
	touch $(STAMP)

venv: $(STAMP)

# exits non-zero (naming the check) when a Table II check fails; rerunning resumes from the finished phases
demo: $(STAMP)
	$(PY) -m fsg_jax.demo --out $(DEMO_DIR)

# docs/performance.md from benchmarks/results/*.json
docs: $(STAMP)
	$(PY) benchmarks/performance_doc.py

# the test files on TEST_WORKERS pytest-xdist workers (a file's tests stay on one worker: they share its
# compiled functions); TEST_WORKERS=0 runs them in this process
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile) $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) benchmarks/convert.py

# The staged training of FSG-Net on a small synthetic dataset (CPU, minutes): every stage's :quick config,
# in the paper's order, each stage loading the earlier stages' weights from their work dirs (runs/*_quick).
QUICK_DATA ?= synthetic_out
quick-data: $(STAMP)
	test -d $(QUICK_DATA) || ( $(PY) -m fsg_jax.cli synth --out synthetic_root --scene-ids 0,1,2,3,4,5,100,101,130,160 --frames 6 --objects 4 \
	    --classes 12 --points 16 --resolution 320x180 --no-progress && \
	  $(PY) -c "from fsg_jax.data.convert import convert, ConvertParams; \
	    convert('synthetic_root', '$(QUICK_DATA)', params=ConvertParams(min_class_pixels=256), progress=False)" )

quick-train: quick-data
	$(VENV)/bin/fsg-jax train --config experiments/fss_asgnet.py:quick,fold=3 --workdir runs/fss_fold3_quick \
	  --config.data.path=$(QUICK_DATA)
	for s in backbone angle width quality; do \
	  $(VENV)/bin/fsg-jax train --config experiments/$$s.py:quick --workdir runs/$${s}_quick \
	    --config.data.path=$(QUICK_DATA) || exit 1; done
	$(VENV)/bin/fsg-jax plot runs/backbone_quick runs/angle_quick runs/width_quick runs/fss_fold3_quick \
	  runs/quality_quick --out runs/quick_curves.png

# Every paper-size stage for 2 steps at 721 px on a small 1280 x 720 synthetic dataset, from upstream-layout
# weight files (random values) read by import-weights, then the tables for a few episodes; prints each
# stage's step time and peak memory. Not part of `make test` (minutes per stage on a CPU).
paper-smoke: $(STAMP)
	$(PY) benchmarks/paper_smoke.py --out $(or $(PAPER_SMOKE_DIR),/tmp/paper_smoke)

bench-train: $(STAMP)
	$(PY) benchmarks/train_step.py --torch-threads 1 --json benchmarks/results/train_step.json

# Items/s and CPU ms per item of every stage's training batches at paper size (the paper configs, the trainer's
# sampler and loader) for INPUT_WORKERS workers, on a small synthetic 1280 x 720 dataset written to
# INPUT_BENCH_DIR on first use, next to the items/s a GPU consumes (the train steps' FLOPs, H100 peaks).
INPUT_BENCH_DIR ?= /tmp/fsg_input_bench
INPUT_WORKERS ?= 1,2
bench-input: $(STAMP)
	$(PY) benchmarks/input_pipeline.py --make-data $(INPUT_BENCH_DIR) --workers $(INPUT_WORKERS) \
	  --json benchmarks/results/input_pipeline.json

clean:
	rm -rf $(DEMO_DIR) .pytest_cache
