"""DDP on CPU (gloo): two processes on a tiny config follow the loss curve of one process on the same global batch.

The processes are started the way torchrun starts them (RANK, LOCAL_RANK, WORLD_SIZE, MASTER_ADDR,
MASTER_PORT in the environment); Debian's torch 1.13 torchrun itself fails under Python 3.11.
"""
import json
import os
import socket
import subprocess
import sys

import pytest

from synthetic_dataset import write_dataset

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TRAIN_PY = os.path.join(REPO, "tools", "train", "train.py")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(world: int, out: str, args) -> None:
    port = free_port()
    procs = []
    for rank in range(world):
        env = dict(os.environ, RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world),
                   MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), OMP_NUM_THREADS="1")
        procs.append(subprocess.Popen([sys.executable, TRAIN_PY, "--out", out] + args, env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    for rank, (p, text) in enumerate(zip(procs, outputs)):
        assert p.returncode == 0, f"rank {rank} of {world} failed:\n{text}"


def read_log(out: str):
    return [json.loads(line) for line in open(os.path.join(out, "log.jsonl"))]


def test_two_gloo_processes_match_one_process(tmp_path):
    train = write_dataset(str(tmp_path / "train"), maps=5, cases_per_map=32, rows=5, cols=5, seed=11)
    val = write_dataset(str(tmp_path / "val"), maps=2, cases_per_map=15, rows=5, cols=5, seed=12)
    args = ["--data", train, "--val-data", val, "--config", "tiny", "--d-model", "16", "--n-layers", "2",
            "--n-heads", "2", "--d-ff", "32", "--dropout", "0", "--device", "cpu", "--batch-size", "16",
            "--steps", "12", "--log-every", "1", "--eval-every", "6", "--lr", "5e-3", "--seed", "2", "--quiet"]
    launch(1, str(tmp_path / "one"), args)
    launch(2, str(tmp_path / "two"), args)
    one, two = read_log(str(tmp_path / "one")), read_log(str(tmp_path / "two"))
    assert [r["step"] for r in one] == [r["step"] for r in two]
    train_one = [r["loss"] for r in one if "loss" in r]
    train_two = [r["loss"] for r in two if "loss" in r]
    assert len(train_one) == 12
    assert train_two == pytest.approx(train_one, rel=1e-5)
    assert train_one[-1] != pytest.approx(train_one[0], rel=1e-3)  # the weights moved: the curves are not flat
    val_one = [r["val_loss"] for r in one if "val_loss" in r]
    val_two = [r["val_loss"] for r in two if "val_loss" in r]
    assert len(val_one) == 2 and val_two == pytest.approx(val_one, rel=1e-5)
    # Rank 0 alone writes the run directory: one log line per record, one checkpoint, one export.
    assert len(two) == len(one)
    assert sorted(os.listdir(tmp_path / "two")) == ["checkpoint.pt", "log.jsonl", "model.safetensors", "result.json"]
