"""Train a tiny model for a few steps with PyTorch, export it, run it in C++ (`riskstar infer`, the
Eigen forward pass) and compare with the PyTorch outputs of the same file.

Needs RISKSTAR_BINARY (ctest sets it); skipped when it is unset or the binary has no `infer` yet.
Bound: max |C++ - PyTorch float64| / max |PyTorch| <= 1e-5, float32 rounding through a few layers.
"""
import os
import subprocess

import numpy as np
import pytest
import torch

from riskstar_train.export import load_exported
from riskstar_train.train import run
from synthetic_dataset import write_dataset

BINARY = os.environ.get("RISKSTAR_BINARY")


def infer_available() -> bool:
    if not BINARY or not os.path.exists(BINARY):
        return False
    return subprocess.run([BINARY, "infer", "--help"], capture_output=True).returncode == 0


pytestmark = pytest.mark.skipif(not infer_available(), reason="RISKSTAR_BINARY unset or without `riskstar infer`")


@pytest.mark.parametrize("input_kind,norm,dtype", [("cell", "pre", "F32"), ("full", "post", "F32"),
                                                   ("cell", "post", "BF16")])
def test_cpp_forward_matches_pytorch_on_a_trained_model(tmp_path, input_kind, norm, dtype):
    data = write_dataset(str(tmp_path / "data"), maps=4, cases_per_map=12, rows=6, cols=7, seed=21)
    weights = str(tmp_path / "model.safetensors")
    run(["--data", data, "--out", str(tmp_path / "run"), "--config", "tiny", "--d-model", "16", "--n-layers", "2",
         "--n-heads", "2", "--d-ff", "24", "--input-kind", input_kind, "--norm", norm, "--device", "cpu",
         "--steps", "5", "--batch-size", "8", "--lr", "1e-2", "--quiet", "--export", weights,
         "--export-dtype", dtype])
    out = str(tmp_path / "cpp.npy")
    subprocess.run([BINARY, "infer", "--weights", weights, "--maps", os.path.join(data, "maps.npy"),
                    "--cases", os.path.join(data, "cases.npy"), "--out", out, "--threads", "2"],
                   check=True, capture_output=True)
    cpp = np.load(out)
    model, _ = load_exported(weights)  # the weights as stored (BF16 values widened exactly)
    maps = np.load(os.path.join(data, "maps.npy")).reshape(4, -1)
    cases = np.load(os.path.join(data, "cases.npy"))
    with torch.no_grad():
        want = model.double()(torch.from_numpy(maps[cases[:, 0]]).double(), torch.from_numpy(cases[:, 1]),
                              torch.from_numpy(cases[:, 2])).numpy()
    assert cpp.shape == want.shape == (len(cases), 42)
    error = np.max(np.abs(cpp - want)) / np.max(np.abs(want))
    assert error <= 1e-5, f"C++ vs PyTorch relative error {error:.2e}"
    assert np.std(want) > 0.01  # a trained, non-constant model
