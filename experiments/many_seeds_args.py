"""Print `pour.py --many-seeds`'s settings as --set arguments, for the GPU scripts
(device_ab_1024.sh, device_speed.sh), on the last line of stdout: importing MJX without
mujoco-warp prints a line to stdout first ("Failed to import warp")."""

from gpsjax.experiment.configs import MANY_SEEDS

print(" ".join("--set " + s for s in MANY_SEEDS))
