#!/usr/bin/env bash
# Second H100 call (2026-12-25, nineteenth session): the M-step's stacked moments (a55ca23,
# gpsjax.dynamics.second_moments) against 18193ec's einsum at 1,024 seeds with the four many-seed
# settings (device_ab_1024.sh, .gpu/old = `git archive 18193ec gpsjax`), then the whole
# 1,024-seed x 40-iteration run at a55ca23 (run_many_seeds.py, checkpoints every 10 iterations).
set -u
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_gpu/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 PYTHONUNBUFFERED=1
bash experiments/device_ab_1024.sh .gpu/old 2>&1 | grep -v -i warn | tee $OUT/ab_mstep.txt
echo "== $(date +%T) whole run, the four settings, git $(git rev-parse --short HEAD 2>/dev/null)" | tee $OUT/run_4.txt
/usr/bin/time -v timeout 330 python3 experiments/run_many_seeds.py /tmp/run --checkpoint-every 10 2>&1 | grep -v warp | grep "wall in all\|Elapsed\|Maximum resident" | tee -a $OUT/run_4.txt
python3 -c "import json; r=json.load(open('/tmp/run/results.json')); w=[i['wall_s'] for i in r['iterations']]; print('iterations wall_s', [round(x,3) for x in w]); print('sum of the iterations', round(sum(w),1), 's; compile', r.get('timing')); print('final mean abs error', r['iterations'][-1]['mean_abs_error_g'])" 2>&1 | tee -a $OUT/run_4.txt
