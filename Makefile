# Two entry points: `make demo` (the synthetic end-to-end demo) and `make test`.
# Both create .venv on first use; nothing has to be installed by hand.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO_DIR ?= demo_out

.PHONY: demo test venv clean bench quick-data quick-train bench-train bench-input docs paper-smoke gpu-wheels bench-gpu bench-bf16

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
# sampler and loader) for INPUT_WORKERS thread and process workers (median of INPUT_REPEATS runs), on a small
# synthetic 1280 x 720 dataset written to INPUT_BENCH_DIR on first use, next to the items/s a GPU consumes (the
# train steps' FLOPs, H100 peaks).
INPUT_BENCH_DIR ?= /tmp/fsg_input_bench
INPUT_WORKERS ?= 1,2
INPUT_REPEATS ?= 3
bench-input: $(STAMP)
	$(PY) benchmarks/input_pipeline.py --make-data $(INPUT_BENCH_DIR) --workers $(INPUT_WORKERS) \
	  --repeats $(INPUT_REPEATS) --json benchmarks/results/input_pipeline.json

# The GPU benchmark (docs/performance.md, "The GPU benchmark"). `make gpu-wheels` (here, with the venv) writes
# GPU_BUNDLE: wheels/ = the packages the GPU machine's Python 3.12 lacks, as cp312 manylinux wheels (promise has
# no wheel on the registry: built here, pure Python), and data/ = the synthetic 1280 x 720 dataset
# (benchmarks/input_pipeline.py's, made in GPU_DATA_SRC). `make bench-gpu` (on the GPU machine, no venv) runs
# benchmarks/run_gpu.sh, which installs the missing wheels into /tmp and writes GPU_OUT/gpu.json.
GPU_BUNDLE ?= gpu_bundle
GPU_DATA_SRC ?= /tmp/fsg_gpu_bundle_src
GPU_OUT ?= /tmp/fsg_gpu_out
GPU_WHEELS := ml_collections==1.1.0 tensorflow-datasets==4.9.10 array_record==0.8.6 dm-tree==0.1.10 \
  immutabledict==4.3.1 tensorflow-metadata==1.21.0 toml==0.10.2 wrapt==2.5.2 six==1.17.0 termcolor==3.4.0 \
  simple-parsing==0.1.9 docstring_parser==0.18.0 absl-py==2.5.1 etils==1.15.0 PyYAML==6.0.5 psutil==7.2.2 \
  protobuf==6.33.6
gpu-wheels: $(STAMP)
	mkdir -p $(GPU_BUNDLE)/wheels
	$(PY) -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
	  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
	  -d $(GPU_BUNDLE)/wheels $(GPU_WHEELS)
	$(PY) -m pip wheel -q --no-deps -w $(GPU_BUNDLE)/wheels promise==2.3
	test -f $(GPU_BUNDLE)/data/graspnet_planar/1.0.0/dataset_info.json || ( \
	  $(PY) -c "import sys; sys.path.insert(0, 'benchmarks'); import input_pipeline; \
	    input_pipeline.make_data('$(GPU_DATA_SRC)', False)" && \
	  rm -rf $(GPU_BUNDLE)/data && cp -r $(GPU_DATA_SRC)/dataset $(GPU_BUNDLE)/data )
	du -sh $(GPU_BUNDLE)/wheels $(GPU_BUNDLE)/data

bench-gpu:
	bash benchmarks/run_gpu.sh $(GPU_OUT)

# bfloat16 against float32: the loss of every stage's first steps on both (docs/performance.md, ~5 min)
bench-bf16: $(STAMP)
	$(PY) benchmarks/bf16_tracks.py --json benchmarks/results/bf16_tracks.json
	$(PY) benchmarks/performance_doc.py

clean:
	rm -rf $(DEMO_DIR) .pytest_cache
