"""The one-model scripts end to end on a few maps: tools/gpu/train_tune_e2e.sh (which runs
tools/train/train_one.sh) on the CPU with a tiny model, then the offset it chose in the weights."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from riskstar_train.export import read_safetensors

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BINARY = os.environ.get("RISKSTAR_BINARY")


@pytest.mark.skipif(not BINARY, reason="needs RISKSTAR_BINARY (ctest sets it)")
def test_train_tune_script_writes_weights_card_and_chosen_offset(tmp_path):
    maps = np.load(os.path.join(REPO, "tests", "data", "seed-maps", "wind.npy"))[:12]
    np.save(tmp_path / "wind.npy", maps)
    (tmp_path / "wind-split.txt").write_text(
        "".join(("val" if i % 4 == 0 else "train") + f" seed/{i}\n" for i in range(len(maps))))
    out = tmp_path / "out"
    env = dict(os.environ, DEVICE="cpu", SKIP_E2E="1", OUT=str(out), WORK=str(tmp_path / "work"),
               RISKSTAR=BINARY, NAME="t", MAPS=str(tmp_path / "wind.npy"), CONFIG="tiny", TRAIN_SECONDS="2",
               TRAIN_CASES="300", VAL_CASES="40", TUNE_CASES="10", OFFSETS="0 0.5", BATCH="32",
               EXTRA_TRAIN_ARGS="--reachable-only --no-compile", PYTHON=sys.executable, THREADS="2")
    run = subprocess.run(["bash", "tools/gpu/train_tune_e2e.sh"], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=1200)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert (out / "t.md").exists()
    rows = [json.loads(line) for line in open(out / "tune.jsonl")]
    assert [(row["floor"], row["offset"]) for row in rows] == [("none", 0.0), ("none", 0.5), ("bfs", 0.0), ("bfs", 0.5)]
    assert all(0.0 <= row["optimal"] <= 1.0 and row["expanded"] > 0 and row["cases"] == 10 for row in rows)
    _, metadata, _ = read_safetensors(str(out / "t.safetensors"))
    config = json.loads(metadata["config"])
    assert config["loss_cells"] == "reachable"
    assert config["table_offset"] in (0.0, 0.5)
    floor = config.get("table_floor", "none")  # written only when not none
    assert floor in ("none", "bfs")
    assert f"table rule chosen on the validation split: table_floor {floor}, table_offset" in run.stdout
    card = (out / "t.md").read_text()
    assert "## table_floor and table_offset (chosen on the validation split)" in card
    assert f"**table_floor {floor}, table_offset {config['table_offset']}**" in card and "| bfs | 0.5 |" in card
