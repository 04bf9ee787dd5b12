#!/usr/bin/env bash
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_gpu/*.whl || exit 1
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv
for t in old new; do
  if [ $t = new ]; then P=/tmp/site:$PWD; else P=/tmp/site:$PWD/.gpu/$t; fi
  echo "== $(date +%T) $t"
  PYTHONPATH=$P timeout 100 python3 experiments/bench_gps.py --seeds 1 --no-parts --name one_$t 2>&1 | grep "^{" | tee -a $OUT/one.txt
done
