#!/usr/bin/env python3
"""Command line for riskstar_train.export: checkpoint -> weights file, or the C++ golden sets."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from riskstar_train.export import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
