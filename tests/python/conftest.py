"""pytest setup for the training tests: makes riskstar_train and the synthetic dataset writer importable."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
for path in (os.path.join(REPO, "tools", "train"), HERE):
    if path not in sys.path:
        sys.path.insert(0, path)
