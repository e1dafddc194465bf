"""Runs the CUDA kernels' index-map checks (kernels/cuda/*_check.py): numpy replays of each
tensor-core kernel's shared-memory layouts, fragment and descriptor addressing against plain
products, so a broken index map fails here, on machines without a GPU too."""
import pathlib
import subprocess
import sys

import pytest

CHECKS = sorted((pathlib.Path(__file__).resolve().parents[2] / "kernels" / "cuda").glob("*_check.py"))


def test_there_are_checks():
    # fused_fragments (the fused whole-model kernel); the glob must not come back short.
    assert any(path.stem == "fused_fragments_check" for path in CHECKS), CHECKS


@pytest.mark.parametrize("script", CHECKS, ids=lambda path: path.stem)
def test_index_map_check_passes(script):
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip().endswith("ok"), result.stdout
