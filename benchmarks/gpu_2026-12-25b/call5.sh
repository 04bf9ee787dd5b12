#!/usr/bin/env bash
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_gpu/*.whl && export PYTHONPATH=/tmp/site:$PWD || exit 1
bash .gpu/ab3.sh old c new 2>&1 | grep -v -i warn
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 XLA_FLAGS=--xla_gpu_enable_command_buffer= PYTHONUNBUFFERED=1
timeout 150 python3 .gpu/prof2.py it 2>&1 | grep -v -i warn | head -5
