#!/usr/bin/env bash
# The 1,024-seed iteration's kernels by source line and by HLO instruction on the H100, with the
# four many-seed settings at a55ca23's gpsjax (bench_profile.py --kernels, no CUDA graphs).
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_gpu/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 PYTHONUNBUFFERED=1
M=$(python3 experiments/many_seeds_args.py 2>/dev/null | tail -1); [ -n "$M" ] || exit 1
cd experiments && XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 400 python3 bench_profile.py --seeds 1024 --kernels --top 40 --name profile_1024_h100 $M 2>&1 | grep -v -i "warn\|warp" | tail -5
cp ../benchmarks/profile_1024_h100_gpu.* $OUT/ 2>/dev/null; ls $OUT
