#!/usr/bin/env bash
set -u
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=0.95
M=$(PYTHONPATH=/tmp/site:$PWD python3 experiments/many_seeds_args.py 2>/dev/null | tail -1); [ -n "$M" ] || exit 1
nvidia-smi --query-gpu=name --format=csv
for t in "$@"; do
  if [ $t = new ]; then P=/tmp/site:$PWD; else P=/tmp/site:$PWD/.gpu/$t; fi
  echo "== $(date +%T) $t"
  PYTHONPATH=$P timeout 115 python3 experiments/bench_gps.py --seeds 1024 --no-parts --name ab_$t $M 2>&1 | grep "^{" | tee -a $OUT/ab.txt
done
