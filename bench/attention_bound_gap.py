#!/usr/bin/env python3
"""How far the bounded softmax's offset lies above each attention row's max, on the CPU (the
resident attention kernel's default since v26; docs/inference.md, bench/HISTORY.md v26).

The kernel takes P = 2^(s log2(e) / sqrt(D) - b + 96) with b = |q| max_j |k_j| log2(e) / sqrt(D),
the Cauchy-Schwarz bound on row q's scores s = q.k_j (q and k rounded to bf16, as the kernel reads
them). The gap G = b - max_j s log2(e) / sqrt(D), in log2 units, decides whether P stays a normal
float32: the kernel keeps a row group whose row sums are at least 2^-80, which holds for G up to
about 176, and runs the others again on its lean path. This prints G's median, 99th and 99.9th
percentiles and maximum per layer, and the share of rows past 176, for each model on the maps
of its training set (wind for wind-*, random otherwise), random starts and goals.

Usage: python3 bench/attention_bound_gap.py [--queries 256] [--seed 0] [weights ...]
"""
import argparse
import math
import os
import sys

import numpy as np
import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "tools", "train"))
from riskstar_train.export import load_exported  # noqa: E402

FALLBACK_GAP = 176.0  # 96 of headroom plus the 80 under 1 that a kept row sum may fall


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="*", help="safetensors files (default: the shipped pre-norm ones)")
    parser.add_argument("--queries", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    files = args.weights or [os.path.join(ROOT, "weights", f"{name}.safetensors")
                             for name in ("wind-128", "wind-256", "random-128")]
    torch.manual_seed(args.seed)
    print("| model | layer | median G | 99% | 99.9% | max | rows past 176 |\n|---|---:|---:|---:|---:|---:|---:|")
    for path in files:
        model, _ = load_exported(path)
        model.eval()
        maps_name = "wind" if os.path.basename(path).startswith("wind") else "random"
        maps = np.load(os.path.join(ROOT, "tests", "data", "seed-maps", f"{maps_name}.npy"))
        count = min(args.queries, maps.shape[0])
        risk = torch.tensor(maps[:count].reshape(count, -1), dtype=torch.float32)
        if risk.shape[1] != model.cfg.tokens:
            print(f"| {os.path.basename(path)} | the {maps_name} maps do not fit its grid | | | | | |")
            continue
        start = torch.randint(0, model.cfg.tokens, (count,))
        goal = torch.randint(0, model.cfg.tokens, (count,))
        gaps = []

        def record(attention, inputs, _output):
            u = inputs[0]
            B, T, _ = u.shape
            qkv = attention.qkv(u).view(B, T, 3, attention.n_heads, attention.head_dim).permute(2, 0, 3, 1, 4)
            q, k = qkv[0].bfloat16().float(), qkv[1].bfloat16().float()
            scale = math.log2(math.e) / math.sqrt(attention.head_dim)
            row_max = (q @ k.transpose(-2, -1)).max(dim=-1).values
            bound = q.norm(dim=-1) * k.norm(dim=-1).max(dim=-1, keepdim=True).values
            gaps.append(((bound - row_max) * scale).flatten())

        hooks = [block.attn.register_forward_hook(record) for block in model.blocks]
        with torch.no_grad():
            model(risk, start, goal)
        for hook in hooks:
            hook.remove()
        for layer, g in enumerate(gaps):
            q = torch.quantile(g, torch.tensor([0.5, 0.99, 0.999, 1.0])).tolist()
            past = (g > FALLBACK_GAP).float().mean().item()
            print(f"| {os.path.basename(path)} | {layer} | {q[0]:.1f} | {q[1]:.1f} | {q[2]:.1f} | {q[3]:.1f} | {past:.2%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
