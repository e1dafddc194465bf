"""A tiny training run on a synthetic dataset: the loss falls, a resumed run equals an uninterrupted one."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from riskstar_train.data import CaseDataset, ShardedBatches
from riskstar_train.export import load_exported
from riskstar_train.train import run
from synthetic_dataset import write_dataset

TINY = ["--config", "tiny", "--d-model", "16", "--n-layers", "1", "--n-heads", "2", "--d-ff", "32",
        "--device", "cpu", "--batch-size", "16", "--quiet", "--seed", "5"]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    train = write_dataset(str(root / "train"), maps=6, cases_per_map=40, rows=5, cols=5, seed=1)
    val = write_dataset(str(root / "val"), maps=2, cases_per_map=24, rows=5, cols=5, seed=2)
    return train, val


def losses(history):
    return [h["loss"] for h in history if "loss" in h]


def test_training_lowers_the_loss_and_exports(datasets, tmp_path):
    train, val = datasets
    result = run(["--data", train, "--val-data", val, "--out", str(tmp_path), "--steps", "80", "--lr", "1e-2",
                  "--log-every", "10", "--eval-every", "40"] + TINY)
    curve = losses(result["history"])
    assert len(curve) == 8
    assert curve[-1] < 0.75 * curve[0], curve  # about 0.6 seen; the start is the variance of the targets
    vals = [h for h in result["history"] if "val_loss" in h]
    assert [h["step"] for h in vals] == [40, 80]
    assert 0.0 <= vals[-1]["val_overestimated"] <= 1.0
    model, config = load_exported(result["export"])
    assert config["steps"] == 80 and config["rows"] == 5 and config["unreachable_cap"] == 30.0
    assert [json.loads(l)["step"] for l in open(tmp_path / "log.jsonl")][:2] == [10, 20]


def test_resume_continues_exactly(datasets, tmp_path):
    train, _ = datasets
    common = ["--data", train, "--steps", "16", "--log-every", "1", "--lr", "5e-3", "--dropout", "0.1"] + TINY
    whole = run(["--out", str(tmp_path / "whole")] + common)
    half = str(tmp_path / "half")
    first = run(["--out", half, "--stop-at", "7"] + common)
    assert first["steps"] == 7
    resumed = run(["--out", half, "--resume"] + common)
    assert resumed["steps"] == 16
    # Same data order, optimizer state, schedule and dropout masks: the same losses, step for step.
    assert losses(resumed["history"]) == pytest.approx(losses(whole["history"]), rel=1e-6)
    assert len(losses(resumed["history"])) == 16


def test_batches_depend_only_on_seed_and_step():
    one = ShardedBatches(100, 20, rank=0, world=1, seed=3)
    shards = [ShardedBatches(100, 20, rank=r, world=2, seed=3) for r in range(2)]
    for step in (0, 4, 5, 13):  # 5 batches an epoch: steps 5 and 13 are in later epochs
        together = np.concatenate([s.indices(step) for s in shards])
        assert np.array_equal(together, one.indices(step))
        assert len(set(one.indices(step))) == 20
    epoch0 = np.concatenate([one.indices(s) for s in range(5)])
    assert sorted(epoch0) == list(range(100))  # each case once an epoch
    with pytest.raises(ValueError, match="divisible"):
        ShardedBatches(100, 21, rank=0, world=2, seed=0)
    with pytest.raises(ValueError, match="fewer than one batch"):
        ShardedBatches(10, 20, rank=0, world=1, seed=0)


def test_dataset_reader_gathers_cases_and_rejects_bad_files(datasets, tmp_path):
    train, _ = datasets
    data = CaseDataset(train, torch.device("cpu"))
    cases = np.load(os.path.join(train, "cases.npy"))
    maps = np.load(os.path.join(train, "maps.npy"))
    targets = np.load(os.path.join(train, "targets.npy"))
    idx = np.array([37, 3, 200])
    risk, start, goal, target = data.batch(idx)
    order = np.sort(idx)  # batches come in ascending case order
    assert np.array_equal(risk.numpy(), maps[cases[order, 0]].reshape(3, -1))
    assert np.array_equal(start.numpy(), cases[order, 1]) and np.array_equal(goal.numpy(), cases[order, 2])
    assert np.array_equal(target.numpy(), targets[order])
    bad = write_dataset(str(tmp_path / "bad"), maps=2, cases_per_map=3, rows=4, cols=4, seed=9)
    m = np.load(os.path.join(bad, "maps.npy"))
    m[1, 2, 3] = 1.7
    np.save(os.path.join(bad, "maps.npy"), m)
    with pytest.raises(ValueError, match=r"value 1.7.* map 1 \(2, 3\) is outside \[0, 1\]"):
        CaseDataset(bad, torch.device("cpu"))
    m[1, 2, 3] = 0.5
    np.save(os.path.join(bad, "maps.npy"), m)
    c = np.load(os.path.join(bad, "cases.npy"))
    c[4, 2] = 16
    np.save(os.path.join(bad, "cases.npy"), c)
    with pytest.raises(ValueError, match="case 4 has goal cell 16, outside"):
        CaseDataset(bad, torch.device("cpu"))
    os.remove(os.path.join(bad, "targets.npy"))
    with pytest.raises(FileNotFoundError, match="targets.npy"):
        CaseDataset(bad, torch.device("cpu"))


def test_model_card_measures_the_exported_file(datasets, tmp_path):
    train, val = datasets
    run_dir = str(tmp_path / "run")
    result = run(["--data", train, "--val-data", val, "--out", run_dir, "--steps", "6", "--log-every", "3"] + TINY)
    card = str(tmp_path / "card.md")
    script = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                          "tools", "train", "model_card.py")
    out = subprocess.run([sys.executable, script, "--name", "tiny-test", "--run", run_dir, "--weights", result["export"],
                          "--out", card, "--eval", f"val={val}", "--eval-cases", "48", "--note", "a note"],
                         capture_output=True, text=True, check=True).stdout
    row = json.loads(out.splitlines()[-1])
    # float32 figures of the exported file equal the end-of-run validation (CPU: no autocast, same cases)
    assert row["model"] == "tiny-test" and row["set"] == "val" and row["steps"] == 6
    assert row["MAE reach"] == pytest.approx(result["val"]["val_mae_reachable"], abs=1e-3)
    text = open(card).read()
    assert "## Validation (measured)" in text and "a note" in text and "6 steps" in text


def test_bad_arguments_and_files_are_one_line_and_status_2(datasets, tmp_path, capsys):
    # Ranges argparse does not check (nan included), a missing dataset, and a damaged checkpoint:
    # each one line naming the option or file, exit status 2, no traceback.
    from riskstar_train import export, train as train_module
    train, _ = datasets
    common = ["--data", train, "--out", str(tmp_path / "bad")] + TINY
    for extra, message in ((["--steps", "-5"], "--steps -5 must be at least 1"),
                           (["--steps", "2", "--lr", "nan"], "--lr nan must be a finite number > 0"),
                           (["--steps", "2", "--batch-size", "0"], "--batch-size 0 must be at least 1"),
                           (["--steps", "2", "--warmup", "1"], "--warmup 1.0 must lie in [0, 1)"),
                           ([], "give exactly one of --steps N or --time-budget SECONDS")):
        with pytest.raises(SystemExit) as stopped:
            train_module.main(common + extra)
        assert stopped.value.code == 2, extra
        assert message in capsys.readouterr().err, extra
    assert train_module.main(["--data", str(tmp_path / "none"), "--out", str(tmp_path / "x"), "--steps", "2"]) == 2
    assert "not a riskstar dataset directory" in capsys.readouterr().err
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(b"garbage\n")
    assert export.main(["--checkpoint", str(damaged), "--out", str(tmp_path / "w.safetensors")]) == 2
    err = capsys.readouterr().err
    assert "damaged.pt: not a checkpoint torch can read" in err and "Traceback" not in err
    script = os.path.join(os.path.dirname(__file__), "..", "..", "tools", "train", "model_card.py")
    card = subprocess.run([sys.executable, script, "--name", "x", "--run", str(tmp_path / "none"),
                           "--weights", str(damaged), "--out", str(tmp_path / "card.md")],
                          capture_output=True, text=True)
    assert card.returncode == 2 and "result.json: not found" in card.stderr, card.stderr
