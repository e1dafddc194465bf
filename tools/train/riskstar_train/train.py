"""Training loop for the heuristic transformer: one process or N under torchrun (DDP), CPU or CUDA."""
from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import math
import os
import subprocess
import sys
import time
from typing import Any, Dict, List, Optional

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

from .data import CaseDataset, ShardedBatches, shard_range
from .export import export_model, load_checkpoint
from .loss import COUNT_KEYS, heuristic_loss, validation_counts, validation_figures
from .model import CONFIGS, ModelConfig, RiskTransformer, count_parameters, make_config

try:  # tqdm is optional (Debian's python3 has none): a plain progress line replaces it
    from tqdm import tqdm  # type: ignore
except ImportError:  # pragma: no cover - depends on the environment
    tqdm = None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Train riskstar's transformer heuristic on a `riskstar dataset` directory. "
                                "Runs alone or under torchrun (one process per GPU).")
    p.add_argument("--data", required=True, help="training dataset directory (maps.npy, cases.npy, targets.npy, meta.json)")
    p.add_argument("--val-data", help="validation dataset directory (same format)")
    p.add_argument("--out", required=True, help="run directory: checkpoint.pt, log.jsonl, model.safetensors")
    p.add_argument("--config", default="compact-128", choices=sorted(CONFIGS), help="named model configuration")
    g = p.add_argument_group("architecture overrides (default: the named config's)")
    g.add_argument("--d-model", type=int)
    g.add_argument("--n-layers", type=int)
    g.add_argument("--n-heads", type=int)
    g.add_argument("--d-ff", type=int)
    g.add_argument("--input-kind", choices=("full", "cell"))
    g.add_argument("--norm", choices=("pre", "post"))
    g.add_argument("--dropout", type=float)
    g.add_argument("--output-scale", type=float, help="default: std of the training targets")
    g.add_argument("--output-offset", type=float, help="default: mean of the training targets")
    t = p.add_argument_group("optimisation")
    t.add_argument("--steps", type=int, help="optimizer steps (give --steps or --time-budget)")
    t.add_argument("--time-budget", type=float, help="seconds of training after the first step; the schedule "
                   "follows elapsed time and training stops when it is spent")
    t.add_argument("--batch-size", type=int, default=256, help="global batch (split evenly over processes)")
    t.add_argument("--lr", type=float, default=1e-3, help="peak learning rate")
    t.add_argument("--min-lr-ratio", type=float, default=0.05, help="final learning rate as a fraction of --lr")
    t.add_argument("--warmup", type=float, default=0.03, help="warm-up as a fraction of the run")
    t.add_argument("--weight-decay", type=float, default=0.01)
    t.add_argument("--grad-clip", type=float, default=1.0, help="max global gradient norm (0: no clipping)")
    t.add_argument("--alpha", type=float, default=1.0, help="weight of the overestimate penalty")
    t.add_argument("--beta", type=float, default=0.0, help="margin of the overestimate penalty, in moves")
    t.add_argument("--reachable-only", action="store_true",
                   help="leave the unreachable cells out of the loss (for search with resource pruning)")
    t.add_argument("--seed", type=int, default=0)
    r = p.add_argument_group("run")
    r.add_argument("--device", default="auto", help="auto (cuda when present), cpu or cuda")
    r.add_argument("--no-compile", action="store_true", help="do not use torch.compile even when present")
    r.add_argument("--no-amp", action="store_true", help="no bf16 autocast on CUDA")
    r.add_argument("--targets-on-device", default="auto", choices=("auto", "yes", "no"),
                   help="copy all targets to the GPU (auto: when they fill under 40%% of free memory)")
    r.add_argument("--eval-every", type=int, default=500, help="validation every N steps (and at the end)")
    r.add_argument("--val-cases", type=int, default=20000, help="validation cases used (the first N)")
    r.add_argument("--log-every", type=int, default=50, help="training loss logged every N steps")
    r.add_argument("--checkpoint-every", type=int, default=1000, help="checkpoint every N steps (and at the end)")
    r.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    r.add_argument("--stop-at", type=int, help="end this invocation at this step (checkpoint written) without "
                   "changing the schedule; continue later with --resume (jobs under a time limit)")
    r.add_argument("--export", help="weights file written at the end (default OUT/model.safetensors)")
    r.add_argument("--export-dtype", choices=("F32", "BF16"), default="F32")
    r.add_argument("--riskstar", default=os.environ.get("RISKSTAR_BINARY"),
                   help="riskstar binary for `riskstar eval` with the exported weights at the end (env RISKSTAR_BINARY); "
                   "skipped when the binary has no learned heuristic")
    r.add_argument("--riskstar-heuristics", default="learned,oracle", help="the --heuristics list of that eval")
    r.add_argument("--riskstar-eval-timeout", type=float, default=600.0, help="seconds before that eval is stopped")
    r.add_argument("--riskstar-eval-args", default="",
                   help="the rest of that eval's arguments, e.g. '--maps M.npy --split val --min-safety 0.8 --cases 1000'")
    r.add_argument("--quiet", action="store_true", help="no progress bar (validation lines still print)")
    return p


class Distributed:
    """Rank, world size and collectives; a world of one when not started by torchrun."""

    def __init__(self, device_arg: str):
        self.enabled = "WORLD_SIZE" in os.environ and "RANK" in os.environ
        self.rank = int(os.environ.get("RANK", 0))
        self.world = int(os.environ.get("WORLD_SIZE", 1))
        self.local_rank = int(os.environ.get("LOCAL_RANK", 0))
        if device_arg not in ("auto", "cpu") and not device_arg.startswith("cuda"):
            raise ValueError(f"--device {device_arg!r}: use auto, cpu, cuda or cuda:N")
        use_cuda = torch.cuda.is_available() if device_arg == "auto" else device_arg.startswith("cuda")
        if use_cuda and not torch.cuda.is_available():
            raise RuntimeError("--device cuda, but torch sees no CUDA device; use --device cpu")
        if use_cuda:
            # Under torchrun each process takes the GPU of its local rank.
            index = self.local_rank if self.enabled else (torch.device(device_arg).index or 0 if ":" in device_arg else 0)
            self.device = torch.device("cuda", index)
            torch.cuda.set_device(self.device)
        else:
            self.device = torch.device("cpu")
        if self.enabled:
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def all_reduce_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.enabled and self.world > 1:
            # gloo has no float64 all-reduce on every build; NCCL needs device tensors.
            t = t.to(self.device)
            dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t

    def broadcast_float(self, value: float) -> float:
        if not (self.enabled and self.world > 1):
            return value
        t = torch.tensor([value], dtype=torch.float64, device=self.device)
        dist.broadcast(t, src=0)
        return float(t.item())

    def barrier(self) -> None:
        if self.enabled and self.world > 1:
            dist.barrier()

    def close(self) -> None:
        if self.enabled:
            dist.destroy_process_group()


def autocast(enabled: bool):
    """bf16 autocast on CUDA; a no-op context elsewhere (torch 1.13 warns for a disabled CUDA autocast)."""
    return torch.autocast("cuda", dtype=torch.bfloat16) if enabled else contextlib.nullcontext()


def lr_at(progress: float, args) -> float:
    """Linear warm-up over the first `warmup` of the run, then cosine decay to lr * min_lr_ratio."""
    if args.warmup > 0 and progress < args.warmup:
        return args.lr * max(progress, 1e-3) / args.warmup
    q = min(1.0, (progress - args.warmup) / max(1e-9, 1.0 - args.warmup))
    floor = args.lr * args.min_lr_ratio
    return floor + 0.5 * (args.lr - floor) * (1.0 + math.cos(math.pi * q))


def make_optimizer(model: nn.Module, args, device: torch.device) -> torch.optim.Optimizer:
    # Weight decay on matrices and embedding tables, none on biases and LayerNorm affines.
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2]
    no_decay = [p for n, p in model.named_parameters() if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": args.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    kwargs: Dict[str, Any] = {"lr": args.lr, "betas": (0.9, 0.95)}
    if device.type == "cuda" and "fused" in inspect.signature(torch.optim.AdamW).parameters:
        kwargs["fused"] = True
    return torch.optim.AdamW(groups, **kwargs)


class Progress:
    """tqdm when importable, else a plain line every 2 s; `write` lines (validation) print even when quiet."""

    def __init__(self, total: Optional[int], initial: int, is_main: bool, quiet: bool, unit: str):
        self.enabled = is_main and not quiet
        self.is_main = is_main
        self.bar = None
        self.total = total
        self.last_print = 0.0
        if self.enabled and tqdm is not None:
            self.bar = tqdm(total=total, initial=initial, unit=unit, dynamic_ncols=True)

    def update(self, step: int, n: int, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix_str(text, refresh=False)
        elif time.time() - self.last_print >= 2.0:
            self.last_print = time.time()
            total = f"/{self.total}" if self.total else ""
            print(f"step {step}{total} {text}", flush=True)

    def write(self, text: str) -> None:
        if not self.is_main:
            return
        if self.bar is not None:
            self.bar.write(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@torch.no_grad()
def evaluate(model: RiskTransformer, data: CaseDataset, dist_info: Distributed, args, amp: bool) -> Dict[str, float]:
    model.eval()
    count = min(args.val_cases, data.size) if args.val_cases > 0 else data.size
    begin, end = shard_range(count, dist_info.rank, dist_info.world)
    totals = torch.zeros(len(COUNT_KEYS), dtype=torch.float64, device=dist_info.device)
    batch = max(256, args.batch_size)
    for lo in range(begin, end, batch):
        risk, start, goal, target = data.batch(np.arange(lo, min(end, lo + batch)))
        with autocast(amp):
            y = model(risk, start, goal)
        totals += validation_counts(y.float(), target, args.beta, data.unreachable_cap).to(totals.device)
    model.train()
    totals = dist_info.all_reduce_sum(totals)
    figures = validation_figures(totals, args.alpha, args.reachable_only)
    figures["val_cases"] = count
    return figures


def riskstar_eval(binary: Optional[str], weights: str, heuristics: str, extra_args: str,
                  timeout: float = 600.0) -> Optional[Dict[str, Any]]:
    """`riskstar eval --heuristics learned,... --weights F EXTRA`; None (with a line saying why) when the
    binary is missing or has no learned heuristic yet."""
    if not binary:
        return None
    if not os.path.exists(binary):
        print(f"riskstar eval skipped: {binary} does not exist", flush=True)
        return None
    try:
        help_text = subprocess.run([binary, "eval", "--help"], capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.TimeoutExpired) as e:
        print(f"riskstar eval skipped: `{binary} eval --help` failed ({e})", flush=True)
        return None
    if "--weights" not in help_text:
        print(f"riskstar eval skipped: {binary} eval takes no --weights (no learned heuristic)", flush=True)
        return None
    flag = "--heuristics" if "--heuristics" in help_text else "--heuristic"
    cmd = [binary, "eval", flag, heuristics, "--weights", weights] + extra_args.split()
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        print(f"riskstar eval stopped after {timeout:.0f} s (--riskstar-eval-timeout): {' '.join(cmd)}", flush=True)
        return {"command": " ".join(cmd), "returncode": None, "stderr": f"timed out after {timeout:.0f} s"}
    if result.returncode != 0 and "unknown heuristic 'learned'" in result.stderr:
        print(f"riskstar eval skipped: {binary} has no learned heuristic yet", flush=True)
        return None
    if result.returncode != 0:
        print(f"riskstar eval failed ({' '.join(cmd)}):\n{result.stderr.strip()}", flush=True)
        return {"command": " ".join(cmd), "returncode": result.returncode, "stderr": result.stderr[-2000:]}
    print(result.stdout, flush=True)
    return {"command": " ".join(cmd), "returncode": 0, "stdout": result.stdout}


def forward_backward(train_model: nn.Module, risk, start, goal, target, args, amp: bool,
                     reachable_below: Optional[float]):
    with autocast(amp):
        y = train_model(risk, start, goal)
    loss, mse, over = heuristic_loss(y, target, args.alpha, args.beta, reachable_below)
    loss.backward()
    return loss, mse, over


def save_checkpoint(path: str, model: RiskTransformer, optimizer, step: int, elapsed: float,
                    history: List[Dict[str, Any]], args, provenance: Dict[str, Any]) -> None:
    state = {
        "model": model.state_dict(),
        "model_config": model.cfg.to_dict(),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "elapsed": elapsed,
        "history": history,
        "args": vars(args),
        "provenance": provenance,
        "rng_cpu": torch.get_rng_state(),
        "rng_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def resolve_model_config(args, train: CaseDataset) -> ModelConfig:
    scale, offset = args.output_scale, args.output_offset
    if scale is None or offset is None:
        sample = train.target_sample(4096, args.seed)
        if args.reachable_only:  # normalise to the values the loss sees
            sample = sample[sample < train.unreachable_cap - 0.5]
        offset = float(sample.mean()) if offset is None else offset
        scale = float(max(sample.std(), 1e-3)) if scale is None else scale
    return make_config(args.config, rows=train.rows, cols=train.cols, d_model=args.d_model, n_layers=args.n_layers,
                       n_heads=args.n_heads, d_ff=args.d_ff, input_kind=args.input_kind, norm=args.norm,
                       dropout=args.dropout, output_scale=scale, output_offset=offset,
                       unreachable_cap=train.unreachable_cap)


def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuses values the run would trip over later (or silently misuse) with one line naming the
    option: argparse checks the types, not the ranges, and lets nan and inf through."""
    def bad(option: str, value: Any, needs: str) -> None:
        parser.error(f"{option} {value} {needs}")

    if (args.steps is None) == (args.time_budget is None):
        parser.error("give exactly one of --steps N or --time-budget SECONDS")
    for option, value in (("--steps", args.steps), ("--batch-size", args.batch_size),
                          ("--eval-every", args.eval_every), ("--log-every", args.log_every),
                          ("--checkpoint-every", args.checkpoint_every), ("--stop-at", args.stop_at),
                          ("--d-model", args.d_model), ("--n-heads", args.n_heads), ("--d-ff", args.d_ff)):
        if value is not None and value < 1:
            bad(option, value, "must be at least 1")
    if args.n_layers is not None and args.n_layers < 0:
        bad("--n-layers", args.n_layers, "must be at least 0")
    if args.val_cases < 1:
        bad("--val-cases", args.val_cases, "must be at least 1")
    for option, value in (("--time-budget", args.time_budget), ("--lr", args.lr),
                          ("--output-scale", args.output_scale)):
        if value is not None and not (math.isfinite(value) and value > 0):
            bad(option, value, "must be a finite number > 0")
    for option, value in (("--weight-decay", args.weight_decay), ("--grad-clip", args.grad_clip),
                          ("--alpha", args.alpha)):
        if not (math.isfinite(value) and value >= 0):
            bad(option, value, "must be a finite number >= 0")
    if not math.isfinite(args.beta):
        bad("--beta", args.beta, "must be a finite number of moves")
    if not (0 <= args.min_lr_ratio <= 1):
        bad("--min-lr-ratio", args.min_lr_ratio, "must lie in [0, 1]")
    if not (0 <= args.warmup < 1):
        bad("--warmup", args.warmup, "must lie in [0, 1)")
    if args.dropout is not None and not (0 <= args.dropout < 1):
        bad("--dropout", args.dropout, "must lie in [0, 1)")
    if args.output_offset is not None and not math.isfinite(args.output_offset):
        bad("--output-offset", args.output_offset, "must be a finite number")
    if not (math.isfinite(args.riskstar_eval_timeout) and args.riskstar_eval_timeout > 0):
        bad("--riskstar-eval-timeout", args.riskstar_eval_timeout, "must be a finite number > 0")


def run(argv: Optional[List[str]] = None) -> Dict[str, Any]:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_arguments(parser, args)
    wall_start = time.time()
    dist_info = Distributed(args.device)
    device = dist_info.device
    try:
        return _train(args, dist_info, device, wall_start)
    finally:
        dist_info.close()


def _train(args, dist_info: Distributed, device: torch.device, wall_start: float) -> Dict[str, Any]:
    is_main = dist_info.is_main
    os.makedirs(args.out, exist_ok=True)
    checkpoint_path = os.path.join(args.out, "checkpoint.pt")
    log_path = os.path.join(args.out, "log.jsonl")
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    train = CaseDataset(args.data, device, args.targets_on_device)
    # --reachable-only: the loss sees the cells whose target is below the dataset's unreachable mark.
    reachable_below = train.unreachable_cap - 0.5 if args.reachable_only else None
    val = CaseDataset(args.val_data, device, args.targets_on_device) if args.val_data else None
    if val is not None and (val.rows, val.cols) != (train.rows, train.cols):
        raise ValueError(f"{args.val_data}: grid {val.rows} x {val.cols} differs from the training set's "
                         f"{train.rows} x {train.cols}")

    resumed = None
    if args.resume:
        if not os.path.exists(checkpoint_path):
            raise FileNotFoundError(f"--resume: {checkpoint_path} does not exist; start without --resume")
        resumed = load_checkpoint(checkpoint_path)
        cfg = ModelConfig(**resumed["model_config"])
    else:
        cfg = resolve_model_config(args, train)
    model = RiskTransformer(cfg).to(device)
    optimizer = make_optimizer(model, args, device)
    step, elapsed = 0, 0.0
    history: List[Dict[str, Any]] = []
    if resumed is None:
        # Every rank builds the same initial weights (seeded above); dropout masks then differ per rank.
        torch.manual_seed(args.seed * 1000 + dist_info.rank)
    else:
        model.load_state_dict(resumed["model"])
        optimizer.load_state_dict(resumed["optimizer"])
        step, elapsed, history = resumed["step"], resumed["elapsed"], resumed["history"]
        # Rank 0's random state continues exactly; the others reseed (their states were not saved).
        torch.set_rng_state(resumed["rng_cpu"])
        if resumed.get("rng_cuda") is not None and device.type == "cuda":
            torch.cuda.set_rng_state_all(resumed["rng_cuda"])
        if dist_info.rank > 0:
            torch.manual_seed(args.seed * 1000 + dist_info.rank + 7919 * step)

    amp = device.type == "cuda" and not args.no_amp
    train_model: nn.Module = model
    if dist_info.enabled:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    eager_model = train_model
    compiled = False
    if not args.no_compile and hasattr(torch, "compile") and device.type == "cuda":
        train_model = torch.compile(train_model)
        compiled = True

    sampler = ShardedBatches(train.size, args.batch_size, dist_info.rank, dist_info.world, args.seed)
    provenance = {
        "config_name": args.config, "trained_on": os.path.abspath(args.data),
        "target": train.meta.get("target"), "source": train.meta.get("source"), "split": train.meta.get("split"),
        "alpha": args.alpha, "beta": args.beta, "loss_cells": "reachable" if args.reachable_only else "all",
        "batch_size": args.batch_size, "lr": args.lr,
        "processes": dist_info.world, "torch": torch.__version__,
    }
    if is_main:
        n_params = count_parameters(model)
        print(f"model {args.config}: {n_params:,} parameters, {cfg.rows}x{cfg.cols} grid, C={cfg.d_model}, "
              f"L={cfg.n_layers}, H={cfg.n_heads}, F={cfg.d_ff}, input {cfg.input_kind}, {cfg.norm}-norm; "
              f"train {train.size:,} cases{f', val {val.size:,}' if val else ''}; {dist_info.world} process(es) on "
              f"{device.type}; amp {'bf16' if amp else 'off'}; compile {'on' if compiled else 'off'}; "
              f"targets on device: {train.targets_device is not None}", flush=True)
        if resumed is not None:
            print(f"resumed from {checkpoint_path} at step {step}", flush=True)
    log_file = open(log_path, "a") if is_main else None

    def log(record: Dict[str, Any]) -> None:
        history.append(record)
        if log_file is not None:
            log_file.write(json.dumps(record) + "\n")
            log_file.flush()

    progress = Progress(args.steps, step, is_main, args.quiet, "step")
    loss_sum = torch.zeros(3, dtype=torch.float64, device=device)
    loss_count = 0
    train_model.train()
    # Time-budget runs measure from the end of the first step (which includes compilation); rank 0's
    # clock decides, broadcast every `sync_every` steps so every rank stops at the same step.
    sync_every = 10
    clock_start = None
    progress_value = 0.0 if args.steps is None else step / args.steps
    # Throughput: steps after the first (compilation) over the time they took, validation and
    # checkpoints left out; the GPU is synchronised at both ends so queued work is counted.
    timed_from_step, side_seconds = None, 0.0
    last_val: Dict[str, float] = {}
    while True:
        if args.stop_at is not None and step >= args.stop_at:
            break
        if args.steps is not None:
            if step >= args.steps:
                break
            progress_value = step / args.steps
        elif step > 0 and step % sync_every == 0:
            now = elapsed + (time.time() - clock_start if clock_start else 0.0)
            progress_value = dist_info.broadcast_float(now / args.time_budget)
            if progress_value >= 1.0:
                break
        lr = lr_at(progress_value, args)
        for group in optimizer.param_groups:
            group["lr"] = lr
        risk, start, goal, target = train.batch(sampler.indices(step))
        optimizer.zero_grad(set_to_none=True)
        try:
            loss, mse, over = forward_backward(train_model, risk, start, goal, target, args, amp, reachable_below)
        except Exception as error:  # torch.compile can fail on an unusual install: train eagerly instead
            if not compiled or clock_start is not None:
                raise
            progress.write(f"torch.compile failed ({type(error).__name__}: {str(error)[:300]}); "
                           "training without it (pass --no-compile to skip the attempt)")
            train_model, compiled = eager_model, False
            optimizer.zero_grad(set_to_none=True)
            loss, mse, over = forward_backward(train_model, risk, start, goal, target, args, amp, reachable_below)
        if args.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        optimizer.step()
        step += 1
        loss_sum += torch.stack([loss.detach(), mse.detach(), over.detach()]).double()
        loss_count += 1
        if clock_start is None:
            if device.type == "cuda":
                torch.cuda.synchronize()
            clock_start = time.time()
            timed_from_step = step

        if step % args.log_every == 0 or (args.steps is not None and step == args.steps):
            totals = dist_info.all_reduce_sum(loss_sum.clone()) / (loss_count * dist_info.world)
            loss_v, mse_v, over_v = totals.tolist()
            record = {"step": step, "loss": loss_v, "mse": mse_v, "over": over_v, "lr": lr,
                      "elapsed": elapsed + (time.time() - clock_start)}
            log(record)
            progress.update(step, args.log_every, f"loss {loss_v:.4f} lr {lr:.2e}")
            loss_sum.zero_()
            loss_count = 0
        side_start = time.time()
        if val is not None and args.eval_every > 0 and step % args.eval_every == 0:
            last_val = evaluate(model, val, dist_info, args, amp)
            log({"step": step, **last_val})
            progress.write(_format_val(step, last_val))
        if is_main and args.checkpoint_every > 0 and step % args.checkpoint_every == 0:
            save_checkpoint(checkpoint_path, model, optimizer, step,
                            elapsed + (time.time() - clock_start), history, args, provenance)
        side_seconds += time.time() - side_start
    progress.close()
    if device.type == "cuda":
        torch.cuda.synchronize()
    train_elapsed = elapsed + (time.time() - clock_start if clock_start else 0.0)
    samples_per_second = None
    if clock_start is not None and step > timed_from_step:
        samples_per_second = (step - timed_from_step) * args.batch_size / max(1e-9, time.time() - clock_start - side_seconds)

    if val is not None and (not history or history[-1].get("step") != step or "val_loss" not in history[-1]):
        last_val = evaluate(model, val, dist_info, args, amp)
        log({"step": step, **last_val})
        progress.write(_format_val(step, last_val))
    result: Dict[str, Any] = {"steps": step, "train_seconds": train_elapsed, "history": history,
                              "val": last_val, "parameters": count_parameters(model),
                              "samples_per_second": samples_per_second,
                              "processes": dist_info.world, "device": str(device),
                              "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
                              "torch": torch.__version__, "compiled": compiled, "amp": amp,
                              "args": vars(args), "model_config": cfg.to_dict()}
    if is_main:
        save_checkpoint(checkpoint_path, model, optimizer, step, train_elapsed, history, args, provenance)
        export_path = args.export or os.path.join(args.out, "model.safetensors")
        export_model(model, export_path, dtype=args.export_dtype, steps=step,
                     train_seconds=round(train_elapsed, 1), **provenance)
        result["export"] = export_path
        result["riskstar_eval"] = riskstar_eval(args.riskstar, export_path, args.riskstar_heuristics,
                                               args.riskstar_eval_args, args.riskstar_eval_timeout)
        result["wall_seconds"] = time.time() - wall_start
        summary = {k: v for k, v in result.items() if k != "history"}
        with open(os.path.join(args.out, "result.json"), "w") as f:
            json.dump(summary, f, indent=2, default=str)
        print(f"done: {step} steps in {train_elapsed:.1f} s of training ({result['wall_seconds']:.1f} s wall), "
              f"exported {export_path}", flush=True)
    if log_file is not None:
        log_file.close()
    dist_info.barrier()
    return result


def _format_val(step: int, v: Dict[str, float]) -> str:
    return (f"step {step} val: loss {v['val_loss']:.4f} mse {v['val_mse']:.4f} mae(reachable) "
            f"{v['val_mae_reachable']:.3f} overestimated {100 * v['val_overestimated']:.2f}% exact "
            f"{100 * v['val_exact']:.2f}% unreachable missed {100 * v['val_unreachable_missed']:.2f}%")


def main(argv: Optional[List[str]] = None) -> int:
    # Bad input (a missing or malformed dataset, a model config that cannot be built) is one line
    # and status 2, not a traceback; anything else is a bug and keeps its traceback.
    try:
        run(argv)
    except (FileNotFoundError, ValueError) as error:
        print(f"train.py: {error}", file=sys.stderr)
        return 2
    return 0
