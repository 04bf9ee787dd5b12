# XLA GPU flags at 1,024 seeds (the many-seed settings): gpsjax's defaults (command buffers) plus one flag each.
set -u
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .gpu/whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv | tee $OUT/flags.txt
M=$(python3 -c "from gpsjax.experiment.configs import MANY_SEEDS; print(' '.join('--set ' + s for s in MANY_SEEDS))" 2>/dev/null | tail -1)
echo "settings: $M" | tee -a $OUT/flags.txt
for F in "" "--xla_gpu_enable_triton_gemm=false" "--xla_gpu_enable_while_loop_double_buffering=true" "--xla_gpu_enable_latency_hiding_scheduler=true" ""; do
  echo "== $(date +%T) XLA_FLAGS='$F'" | tee -a $OUT/flags.txt
  XLA_FLAGS="$F" timeout 110 python3 experiments/bench_gps.py --seeds 1024 --no-parts --name flags $M 2>&1 | grep "^{\|rror\|nknown" | tail -3 | tee -a $OUT/flags.txt
done
