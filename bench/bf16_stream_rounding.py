#!/usr/bin/env python3
"""What rounding the residual stream to bf16 costs in accuracy, on the CPU, before any GPU runs it
(the CUDA option is CudaTransformer::set_bf16_residual; docs/inference.md).

For each shipped model: the float32 model (forward_pooled), the same model with only the residual
stream rounded to bf16 after the input stage and after every residual add (and ln_f's output, as
the CUDA path stores it), and PyTorch's all-bf16 model; the relative L2 error of the last two
against the first, over random queries of the seed generator's mix.

Usage: python3 bench/bf16_stream_rounding.py [--queries 64] [--seed 0] [weights ...]
"""
import argparse
import os
import sys

import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "tools", "train"))
from riskstar_train.export import load_exported  # noqa: E402


def rounded(t: torch.Tensor) -> torch.Tensor:
    return t.to(torch.bfloat16).to(torch.float32)


def stream_rounded_forward(model, risk, start, goal):
    x = rounded(model.embed(risk, start, goal))
    for block in model.blocks:
        x = rounded(x + block.attn(block.ln1(x)))
        x = rounded(x + block.ffn(block.ln2(x)))
    x = rounded(model.ln_f(x))
    return model.head(x.mean(dim=1)) * model.cfg.output_scale + model.cfg.output_offset


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="*", help="safetensors files (default: the shipped pre-norm ones)")
    parser.add_argument("--queries", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    files = args.weights or [os.path.join(ROOT, "weights", f"{name}.safetensors")
                             for name in ("wind-128", "wind-256", "random-128")]
    torch.manual_seed(args.seed)
    print("| model | stream rounded to bf16 | PyTorch all-bf16 |\n|---|---:|---:|")
    for path in files:
        model, _ = load_exported(path)
        model.eval()
        if model.ln_f is None:
            print(f"| {os.path.basename(path)} | post-norm: the option does not apply | |")
            continue
        T, B = model.cfg.tokens, args.queries
        u = torch.rand(B, T)
        risk = torch.where(u < 0.2, torch.ones_like(u),
                           torch.where(u < 0.4, torch.zeros_like(u), 0.01 * torch.rand(B, T)))
        start, goal = torch.randint(0, T, (B,)), torch.randint(0, T, (B,))
        with torch.no_grad():
            reference = model.forward_pooled(risk, start, goal)
            stream = stream_rounded_forward(model, risk, start, goal)
            everything = model.to(torch.bfloat16).forward_pooled(risk.bfloat16(), start, goal).float()

        def error(out):
            return ((out - reference).norm() / reference.norm()).item()

        print(f"| {os.path.basename(path)} | {error(stream):.2e} | {error(everything):.2e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
