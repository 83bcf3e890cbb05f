#!/bin/bash
# Manual check (not run by CI): SIGKILL a real `fsg-jax train` mid-run (possibly inside a checkpoint write),
# run the same command again, compare with an uninterrupted run bit for bit.
#   PYTHON=.venv/bin/python benchmarks/kill_resume.sh [WORKDIR=/tmp/kt] [DATASET=synthetic_out]   (repo root)
K=${1:-/tmp/kt}
DATA=${2:-synthetic_out}
PY=${PYTHON:-python}
W=$(pwd)
CMD="env PYTHONPATH=$W $PY -m fsg_jax.cli train --config $W/experiments/backbone.py:quick --config.data.path=$DATA
     --config.train.num_steps=60 --config.train.ckpt_every=7 --config.train.log_every=1 --no-progress"
rm -rf "$K"; mkdir -p "$K"
$CMD --workdir "$K/full" > "$K/full.log" 2>&1 || { echo "uninterrupted run failed, see $K/full.log"; exit 1; }
setsid $CMD --workdir "$K/killed" > "$K/k1.log" 2>&1 &
PID=$!
for _ in $(seq 1 600); do
  sleep 1
  n=$(cat "$K/killed/metrics.jsonl" 2>/dev/null | grep -c '"train"')
  [ "$n" -ge 25 ] && break
done
kill -9 $PID; sleep 1
echo "killed after $(grep -c '"train"' "$K/killed/metrics.jsonl") logged steps; ckpt/: $(ls "$K/killed/ckpt" | tr '\n' ' ')"
$CMD --workdir "$K/killed" > "$K/k2.log" 2>&1
grep resumed "$K/k2.log"
env PYTHONPATH=$W $PY -c "
import sys, numpy as np, jax
from fsg_jax.train import checkpoint as c
a = c.restore('$K/full/ckpt'); b = c.restore('$K/killed/ckpt')
la, lb = jax.tree.leaves(a['params']), jax.tree.leaves(b['params'])
same = len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))
same_opt = all(np.array_equal(a['opt_state'][k], b['opt_state'][k]) for k in a['opt_state'])
print('steps', a['step'], b['step'], '| bit-identical params:', same, '| optimizer state:', same_opt)
sys.exit(0 if same and same_opt and a['step'] == b['step'] else 1)
"
