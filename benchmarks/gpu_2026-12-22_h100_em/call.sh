set -u
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .gpu/whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv | tee $OUT/ab.txt
(cd experiments && PYTHONPATH=/tmp/site:$PWD/.. timeout 170 python3 bench_em.py) > $OUT/em.txt 2>&1
cp benchmarks/em_gpu.* $OUT/ 2>/dev/null
M="--set gps.policy_fit.step_dtype=float32 --set gps.policy_fit.sample_dtype=float32 --set gps.eval_draws=2"
for t in old mid new; do
  if [ $t = new ]; then P=/tmp/site:$PWD; else P=/tmp/site:$PWD/.gpu/$t; fi
  echo "== $(date +%T) $t" | tee -a $OUT/ab.txt
  PYTHONPATH=$P timeout 115 python3 experiments/bench_gps.py --seeds 1024 --no-parts --name ab_$t $M 2>&1 | grep "^{" | tee -a $OUT/ab.txt
done
