"""Print `pour.py --many-seeds`'s settings as --set arguments, for the GPU scripts
(device_ab_1024.sh, device_speed.sh), on the last line of stdout (the scripts read that line:
before gpsjax.rig dropped it, importing MJX without Warp printed "Failed to import warp" first)."""

from gpsjax.experiment.configs import MANY_SEEDS

print(" ".join("--set " + s for s in MANY_SEEDS))
