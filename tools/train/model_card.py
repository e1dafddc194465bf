#!/usr/bin/env python3
"""Writes a weights/<name>.md model card from a training run (result.json, datasets), measuring the
exported file on validation sets; prints one JSON summary line per measured set on stdout."""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from riskstar_train.data import CaseDataset  # noqa: E402
from riskstar_train.export import load_exported  # noqa: E402
from riskstar_train.loss import COUNT_KEYS, validation_counts, validation_figures  # noqa: E402


@torch.no_grad()
def measure(weights: str, data_dir: str, max_cases: int, device: torch.device, beta: float, alpha: float):
    """Validation figures of the exported weights (float32, no autocast) on the first max_cases cases;
    loss and MSE over the cells the model's loss saw (config key loss_cells)."""
    model, config = load_exported(weights)
    model = model.to(device)
    data = CaseDataset(data_dir, device)
    count = min(max_cases, data.size)
    totals = torch.zeros(len(COUNT_KEYS), dtype=torch.float64, device=device)
    for lo in range(0, count, 2048):
        risk, start, goal, target = data.batch(np.arange(lo, min(count, lo + 2048)))
        totals += validation_counts(model.forward_pooled(risk, start, goal), target, beta, data.unreachable_cap)
    figures = validation_figures(totals, alpha, config.get("loss_cells") == "reachable")
    figures["val_cases"] = count
    return figures


def describe_dataset(path: str) -> str:
    with open(os.path.join(path, "meta.json")) as f:
        meta = json.load(f)
    keep = {k: meta[k] for k in ("source", "split", "target", "cases", "maps", "unreachable_cap", "rows", "cols")
            if k in meta}
    return ", ".join(f"{k} {v}" for k, v in keep.items())


def percent(x):
    return f"{100 * x:.2f}%"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--name", required=True)
    p.add_argument("--run", required=True, help="training run directory (result.json)")
    p.add_argument("--weights", required=True)
    p.add_argument("--out", required=True, help="model card to write (.md)")
    p.add_argument("--eval", action="append", default=[], metavar="LABEL=DIR",
                   help="dataset directory to measure the exported weights on (repeatable)")
    p.add_argument("--eval-cases", type=int, default=20000)
    p.add_argument("--command", default="", help="the command line that trained the model (for the card)")
    p.add_argument("--note", action="append", default=[], help="a line for the card's Run section (repeatable)")
    args = p.parse_args()
    if args.eval_cases < 1:
        p.error(f"--eval-cases {args.eval_cases} must be at least 1")
    for item in args.eval:
        label, equals, path = item.partition("=")
        if not (label and equals and path):
            p.error(f"--eval {item!r} is not LABEL=DIR (e.g. --eval val=/tmp/wind-val)")
    # Bad input (a run without result.json, a missing or damaged file) is one line and status 2.
    try:
        return write_card(args)
    except (FileNotFoundError, ValueError) as error:
        print(f"model_card.py: {error}", file=sys.stderr)
        return 2


def write_card(args: argparse.Namespace) -> int:
    result_path = os.path.join(args.run, "result.json")
    if not os.path.isfile(result_path):
        raise FileNotFoundError(f"{result_path}: not found; --run takes the --out directory of a "
                                "finished train.py run")
    if not os.path.isfile(args.weights):
        raise FileNotFoundError(f"{args.weights}: no such weights file")
    with open(result_path) as f:
        result = json.load(f)
    train_args = result.get("args", {})
    cfg = result["model_config"]
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    measured = {}
    for item in args.eval:
        label, _, path = item.partition("=")
        measured[label] = (path, measure(args.weights, path, args.eval_cases, device,
                                         train_args.get("beta", 0.0), train_args.get("alpha", 1.0)))
    size = os.path.getsize(args.weights)
    lines = [
        f"# {args.name}",
        "",
        f"`{os.path.basename(args.weights)}`: riskstar transformer heuristic, {result['parameters']:,} parameters, "
        f"{size / 2 ** 20:.2f} MiB ({train_args.get('export_dtype', 'F32')}). Format: docs/model-format.md.",
        "",
        "## Configuration",
        f"- named config `{train_args.get('config')}`: " + ", ".join(
            f"{k} {cfg[k]}" for k in ("rows", "cols", "d_model", "n_layers", "n_heads", "d_ff", "input_kind", "norm",
                                      "dropout", "output_scale", "output_offset", "unreachable_cap")),
        f"- loss MSE + alpha * mean(max(y - y* + beta, 0)), alpha {train_args.get('alpha')}, beta {train_args.get('beta')}"
        + (", means over the reachable cells only (`--reachable-only`: use the model with resource pruning, "
           "`--prune` or `learned+prune`)" if train_args.get("reachable_only") else ", means over all cells"),
        f"- AdamW lr {train_args.get('lr')} (warm-up {train_args.get('warmup')} of the run, cosine to "
        f"{train_args.get('min_lr_ratio')} x), weight decay {train_args.get('weight_decay')}, global batch "
        f"{train_args.get('batch_size')}, grad clip {train_args.get('grad_clip')}, seed {train_args.get('seed')}",
        "",
        "## Data",
        f"- training: {describe_dataset(train_args['data'])}",
    ]
    if train_args.get("val_data"):
        lines.append(f"- validation during training: {describe_dataset(train_args['val_data'])}")
    lines += [
        "",
        "## Run",
        f"- {result['steps']} steps, {result['train_seconds']:.0f} s of training, {result.get('wall_seconds', 0):.0f} s "
        f"wall for train.py (dataset loading, compilation, validation and export included), "
        f"{result['steps'] * train_args.get('batch_size', 0):,} samples seen",
        f"- card: {result.get('device_name', result.get('device'))}, {result.get('processes', 1)} process(es), "
        f"torch {result.get('torch')}; {result.get('samples_per_second') or 0:,.0f} samples/s",
    ]
    lines += [f"- {note}" for note in args.note]
    if args.command:
        lines.append(f"- command: `{args.command}`")
    lines += ["", "## Validation (measured)",
              "Definitions (tools/train/riskstar_train/loss.py): cells with target < unreachable_cap - 0.5 are "
              "reachable; a reachable cell is overestimated when round(y) > y* + 0.5, exact when |round(y) - y*| <= 0.5; "
              "an unreachable cell is missed when y < unreachable_cap - 0.5.", "",
              "| set | cases | loss | MSE | MAE (reachable) | overestimated | exact | unreachable missed |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    rows = []
    if result.get("val"):
        rows.append(("during training" + (" (bf16 autocast)" if result.get("amp") else ""), result["val"]))
    rows += [(f"{label}: exported file, float32", figures) for label, (_, figures) in measured.items()]
    for label, v in rows:
        lines.append(f"| {label} | {v['val_cases']} | {v['val_loss']:.4f} | {v['val_mse']:.4f} | "
                     f"{v['val_mae_reachable']:.3f} | {percent(v['val_overestimated'])} | {percent(v['val_exact'])} | "
                     f"{percent(v['val_unreachable_missed'])} |")
    ev = result.get("riskstar_eval")
    lines += ["", "## riskstar eval"]
    if ev and ev.get("returncode") == 0:
        lines += [f"`{ev['command']}`", "", "```", ev["stdout"].strip(), "```"]
    elif ev:
        lines += [f"`{ev['command']}` failed: {ev.get('stderr', '').strip()[:500]}"]
    else:
        lines += ["not run by train.py (no `--riskstar` binary given, or it has no learned heuristic); "
                  "tools/gpu/train_tune_e2e.sh appends its validation eval rows below."]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    # One summary row per measured set, as JSON lines (gpu_train.sh makes the table).
    for label, (_, v) in measured.items():
        print(json.dumps({"model": args.name, "set": label, "steps": result["steps"],
                          "train_s": round(result["train_seconds"]),
                          "samples/s": round(result.get("samples_per_second") or 0), "MiB": round(size / 2 ** 20, 2),
                          "MAE reach": round(v["val_mae_reachable"], 3), "over": percent(v["val_overestimated"]),
                          "exact": percent(v["val_exact"]), "unreach missed": percent(v["val_unreachable_missed"])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
