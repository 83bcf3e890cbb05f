#!/usr/bin/env bash
# The GPU benchmark in one command on the GPU machine (docs/performance.md, "The GPU benchmark"):
#
#   bash benchmarks/run_gpu.sh OUT [benchmarks/gpu.py arguments ...]
#
# Needs gpu_bundle/ (`make gpu-wheels` on a machine with the venv; carried with the working tree). Installs
# the bundle's wheels that this Python lacks into /tmp/fsg_gpu_site (pip --no-index --no-deps --target), runs
# benchmarks/gpu.py with PYTHONPATH=.:/tmp/fsg_gpu_site on gpu_bundle/data, and writes OUT/gpu.json and
# OUT/gpu.log. The machine's own jax / flax / optax / orbax / torch are used as they are.
set -euo pipefail
OUT=${1:?usage: bash benchmarks/run_gpu.sh OUT [benchmarks/gpu.py arguments ...]}
shift
cd "$(dirname "$0")/.."
BUNDLE=${GPU_BUNDLE:-gpu_bundle}
SITE=${GPU_SITE:-/tmp/fsg_gpu_site}
PY=${PYTHON:-python3}
if [ ! -d "$BUNDLE/wheels" ] || [ ! -d "$BUNDLE/data" ]; then
  echo "run_gpu.sh: $BUNDLE/wheels or $BUNDLE/data is missing: run 'make gpu-wheels' and carry $BUNDLE" >&2
  exit 2
fi
mkdir -p "$OUT"
# the bundle's wheels whose distribution this Python does not have (the machine's own versions win)
missing=$("$PY" - "$BUNDLE/wheels" <<'PYEOF'
import glob, importlib.metadata as md, os, re, sys
norm = lambda name: re.sub(r"[-_.]+", "-", name).lower()
have = {norm(d.metadata["Name"]) for d in md.distributions() if d.metadata["Name"]}
print(" ".join(w for w in sorted(glob.glob(os.path.join(sys.argv[1], "*.whl")))
               if norm(os.path.basename(w).split("-")[0]) not in have))
PYEOF
)
rm -rf "$SITE"
if [ -n "$missing" ]; then
  echo "run_gpu.sh: installing into $SITE: $(for w in $missing; do basename "$w"; done | tr '\n' ' ')"
  # shellcheck disable=SC2086
  "$PY" -m pip install -q --no-index --no-deps --target "$SITE" $missing
fi
# JAX and PyTorch share the GPU: JAX allocates as it goes instead of taking 75 % of the memory up front
export XLA_PYTHON_CLIENT_PREALLOCATE=false
PYTHONPATH=".:$SITE" timeout 560 "$PY" benchmarks/gpu.py --data "$BUNDLE/data" --out "$OUT" "$@" 2>&1 \
  | tee "$OUT/gpu.log"
