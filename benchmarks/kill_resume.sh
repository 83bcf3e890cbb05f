#!/bin/bash
# Manual check (not run by CI): SIGKILL a real `fsg-jax train` mid-run (possibly inside a checkpoint write),
# run the same command again, compare with an uninterrupted run bit for bit.
#   benchmarks/kill_resume.sh [WORKDIR=/tmp/kt] [DATASET=synthetic_out]   (run from the repo root)
W=$(pwd)
CMD="env PYTHONPATH=$W ${PYTHON:-python} -m fsg_jax.cli train --config $W/experiments/backbone.py:quick --config.data.path=$DATA --config.train.num_steps=60 --config.train.ckpt_every=7 --config.train.log_every=1 --no-progress"
K=${1:-$K}; DATA=${2:-synthetic_out}; rm -rf $K; mkdir -p $K
$CMD --workdir $K/full > $K/full.log 2>&1
setsid $CMD --workdir $K/killed > $K/k1.log 2>&1 &
PID=$!
for i in $(seq 1 300); do sleep 1; n=$(cat $K/killed/metrics.jsonl 2>/dev/null | grep -c '"train"'); if [ "$n" -ge 25 ]; then break; fi; done
kill -9 $PID; sleep 1
echo "killed after $(grep -c '"train"' $K/killed/metrics.jsonl) logged steps; ckpts: $(ls $K/killed/ckpt)"
$CMD --workdir $K/killed > $K/k2.log 2>&1
env PYTHONPATH=$W ${PYTHON:-python} -c "
from fsg_jax.train import checkpoint as c
import numpy as np, jax
a = c.restore(c.manager('$K/full/ckpt', None)); b = c.restore(c.manager('$K/killed/ckpt', None))
la, lb = jax.tree.leaves(a['params']), jax.tree.leaves(b['params'])
print('step', a['step'], b['step'], 'bit-identical params:', all(np.array_equal(x, y) for x, y in zip(la, lb)) and len(la) == len(lb),
      'opt:', all(np.array_equal(a['opt_state'][k], b['opt_state'][k]) for k in a['opt_state']))
"
grep resumed $K/k2.log
