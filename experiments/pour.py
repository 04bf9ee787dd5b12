"""The paper's experiment: guided policy search on the pouring rig.

    python experiments/pour.py [--iterations 40] [--seeds 5] [--history 4] [--out runs/pour] ...
    python experiments/pour.py --help

All options and the outputs: gpsjax/experiment/ (cli.py, loop.py).
"""

from gpsjax.experiment.cli import app

if __name__ == "__main__":
    app()
