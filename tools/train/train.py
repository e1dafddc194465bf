#!/usr/bin/env python3
"""Command line for riskstar_train.train (also the torchrun entry point: torchrun --nproc-per-node N train.py ...)."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from riskstar_train.train import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
