"""Train a WSP policy: ``python train.py --algo ppo --timesteps 200000`` (see agents/train.py)."""

import sys

from agents.train_cli import main

if __name__ == "__main__":
    sys.exit(main())
