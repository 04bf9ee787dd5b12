# The whole 1,024-seed x 40-iteration run on an H100 at HEAD (run_many_seeds.py: pour.py's run with
# the many-seed settings through run_experiment; the device lacks pydantic for typer's CLI).
set -u
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .gpu/whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv | tee $OUT/runs.txt
echo "== $(date +%T) whole run, float64 rig, git $(cat .gpu/HEAD 2>/dev/null)" | tee -a $OUT/runs.txt
/usr/bin/time -v timeout 450 python3 experiments/run_many_seeds.py /tmp/run --checkpoint-every 10 2>&1 | grep -v warp | grep -v "^\s*\(Page\|Volun\|Invol\|Swaps\|File\|Socket\|Signals\|Average\|Major\|Minor\|Exit\|Percent\|System time\|User time\)" | tail -8 | tee -a $OUT/runs.txt
python3 -c "import json; r=json.load(open('/tmp/run/results.json')); w=[i['wall_s'] for i in r['iterations']]; print('iterations wall_s', [round(x,3) for x in w]); print('sum of the iterations', round(sum(w),1), 's; compile', r.get('timing')); print('final mean abs error', r['iterations'][-1]['mean_abs_error_g'])" 2>&1 | tee -a $OUT/runs.txt
