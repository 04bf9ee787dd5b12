#!/usr/bin/env bash
# One H100 call (2026-12-25, third session): the batch-512 candidate against the three many-seed
# settings alone at 1,024 seeds (device_ab_1024.sh on this tree), then the whole 1,024-seed x
# 40-iteration run with the candidate (run_many_seeds.py, checkpoints every 10 iterations).
set -u
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_gpu/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 PYTHONUNBUFFERED=1
NEW_SETS="--set gps.policy_fit.batch_size=512" bash experiments/device_ab_1024.sh . 2>&1 | grep -v -i warn | tee $OUT/ab_512.txt
echo "== $(date +%T) whole run, batch 512, git $(git rev-parse --short HEAD 2>/dev/null)" | tee $OUT/run_512.txt
/usr/bin/time -v timeout 330 python3 experiments/run_many_seeds.py /tmp/run --checkpoint-every 10 --set gps.policy_fit.batch_size=512 2>&1 | grep -v warp | grep "wall in all\|Elapsed\|Maximum resident" | tee -a $OUT/run_512.txt
python3 -c "import json; r=json.load(open('/tmp/run/results.json')); w=[i['wall_s'] for i in r['iterations']]; print('iterations wall_s', [round(x,3) for x in w]); print('sum of the iterations', round(sum(w),1), 's; compile', r.get('timing')); print('final mean abs error', r['iterations'][-1]['mean_abs_error_g'])" 2>&1 | tee -a $OUT/run_512.txt
