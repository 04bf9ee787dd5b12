#!/usr/bin/env bash
# One seed, old (.gpu/old = 18193ec) against new (the stacked M-step, a55ca23), default settings:
# the 0.3 s target. The same script as the eighteenth session's.
exec bash "$(dirname "$0")/../gpu_2026-12-25b/one.sh"
