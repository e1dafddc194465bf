"""tools/gpu/train_32.sh (issue 6, 32 x 32 maps) end to end on the CPU with a tiny model: its checks,
the forward check at T = 1,024, train_tune_e2e.sh, the test-split eval and the files it hands back."""
import json
import os
import subprocess
import sys

import pytest

from riskstar_train.export import read_safetensors

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BINARY = os.environ.get("RISKSTAR_BINARY")


@pytest.mark.skipif(not BINARY, reason="needs RISKSTAR_BINARY (ctest sets it)")
def test_train_32_dry_run_writes_weights_card_and_test_eval(tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, RISKSTAR=BINARY, DEVICE="cpu", FAMILY="wind", PYTHON=sys.executable, CONFIG="tiny",
               EXTRA_TRAIN_ARGS="--reachable-only --no-compile --d-model 8 --n-layers 1 --n-heads 2 --d-ff 8",
               TRAIN_SECONDS="1", TRAIN_CASES="400", VAL_CASES="16", TUNE_CASES="6", OFFSETS="0 0.5",
               EVAL_CASES="6", BATCH="8", BUDGET="900", THREADS="2", WORK=str(tmp_path / "work"), OUT=str(out))
    env.pop("NAME", None)
    run = subprocess.run(["bash", "tools/gpu/train_32.sh"], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=1200)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-3000:]
    name = "wind32-tiny"
    files = {"pipeline.log", "tune.jsonl", "test-eval.md", "test-eval.json", "summary.md", "result.json",
             f"{name}.safetensors", f"{name}.md"}
    assert set(os.listdir(out)) == files
    _, metadata, _ = read_safetensors(str(out / f"{name}.safetensors"))
    config = json.loads(metadata["config"])
    assert (config["rows"], config["cols"], config["unreachable_cap"]) == (32, 32, 128.0)
    assert config["loss_cells"] == "reachable"
    rows = json.load(open(out / "test-eval.json"))
    assert [row["heuristic"] for row in rows] == ["manhattan", "bfs+prune", "oracle+prune", "learned+prune"]
    assert all(row["cases"] == 6 and row["split"] == "test" and row["min_safety"] == 0.8 for row in rows)
    assert rows[2]["optimal_rate"] == 1.0
    summary = (out / "summary.md").read_text()
    assert "Test split, 6 seeded cases" in summary and "| learned+prune | 6 |" in summary
    assert "forward check (tiny, 32 x 32" in summary and "finished with status 0" in summary
    assert "rows 32, cols 32" in (out / f"{name}.md").read_text()
