set -u
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .gpu/whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv | tee $OUT/runs.txt
END=$(( $(date +%s) + ${BUDGET:-400} ))
echo "== $(date +%T) whole run, float64 rig" | tee -a $OUT/runs.txt
timeout 280 python3 experiments/run_many_seeds.py /tmp/run --checkpoint-every 10 2>&1 | grep -v warp | tail -3 | tee -a $OUT/runs.txt
python3 -c "import json; r=json.load(open('/tmp/run/results.json')); print('iterations wall_s', [round(i['wall_s'],3) for i in r['iterations']]); print('final mean abs error', r['iterations'][-1]['mean_abs_error_g'])" 2>&1 | tee -a $OUT/runs.txt
M="--set gps.policy_fit.step_dtype=float32 --set gps.policy_fit.sample_dtype=float32 --set gps.eval_draws=2"
for t in old new; do
  left=$(( END - $(date +%s) ))
  [ $left -lt 90 ] && { echo "skip $t: ${left}s left" | tee -a $OUT/runs.txt; break; }
  if [ $t = new ]; then P=/tmp/site:$PWD; else P=/tmp/site:$PWD/.gpu/$t; fi
  echo "== $(date +%T) $t" | tee -a $OUT/runs.txt
  PYTHONPATH=$P timeout $(( left < 110 ? left : 110 )) python3 experiments/bench_gps.py --seeds 1024 --no-parts --name ab_$t $M 2>&1 | grep "^{" | tee -a $OUT/runs.txt
done
