#!/usr/bin/env python3
"""The benchmark weights in PyTorch on the same card as bench_inference_cuda: eager, torch.compile
and CUDA-graph replay, with the card's measured bandwidth and matmul rate as floors, and a table of
our kernels' times (read from bench_inference_cuda's JSON) against PyTorch's.

Usage (on the GPU machine, after bench_inference_cuda wrote the weights):
  python3 bench/torch_inference.py --weights DIR --cuda-json bench.json [--out table.md]
The model is tools/train/riskstar_train/model.py, run through forward_pooled (pool first, as our
kernels do, so both sides do the same arithmetic).
"""
import argparse
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tools", "train"))
from riskstar_train.export import load_exported  # noqa: E402

BATCHES = (1, 8, 64, 512, 4096)


def event_times(fn, min_seconds=0.2, warmup=3, max_reps=200):
    """Median seconds per call of fn, each call timed with CUDA events after a warm-up."""
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    times = []
    start_wall = time.perf_counter()
    while len(times) < max_reps and (len(times) < 3 or time.perf_counter() - start_wall < min_seconds):
        begin, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        begin.record()
        fn()
        end.record()
        end.synchronize()
        times.append(begin.elapsed_time(end) / 1e3)
    return statistics.median(times)


def measure_bandwidth():
    """Bytes read + written per second by a 1 GiB device-to-device copy."""
    x = torch.randn(1 << 28, device="cuda")
    y = torch.empty_like(x)
    seconds = event_times(lambda: y.copy_(x))
    return 2 * x.numel() * 4 / seconds


def measure_matmul(dtype):
    """FLOP/s of an 8192^3 product on random data (float32 without TF32)."""
    torch.backends.cuda.matmul.allow_tf32 = False
    n = 8192
    a = torch.randn(n, n, device="cuda", dtype=dtype)
    b = torch.randn(n, n, device="cuda", dtype=dtype)
    seconds = event_times(lambda: a @ b, min_seconds=0.3)
    return 2 * n ** 3 / seconds


def make_inputs(cfg, batch, dtype, seed=2):
    g = torch.Generator(device="cpu").manual_seed(seed)
    u = torch.rand(batch, cfg.tokens, generator=g)
    risk = torch.where(u < 0.2, torch.ones_like(u), torch.where(u < 0.4, torch.zeros_like(u),
                                                               0.01 * torch.rand(batch, cfg.tokens, generator=g)))
    start = torch.randint(0, cfg.tokens, (batch,), generator=g)
    goal = torch.randint(0, cfg.tokens, (batch,), generator=g)
    return risk.to("cuda", dtype), start.cuda(), goal.cuda()


def graph_replay(fn):
    """Captures fn (static inputs) in a CUDA graph; returns the replay callable."""
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(3):
            fn()
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        fn()
    return graph.replay


def benchmark_key(name):
    """Google Benchmark appends /min_time:..., /manual_time to registered names: drop them."""
    return "/".join(part for part in name.split("/") if not part.startswith(("min_time:", "manual_time")))


def seconds(entry):
    scale = {"ns": 1e-9, "us": 1e-6, "ms": 1e-3, "s": 1.0}[entry.get("time_unit", "ns")]
    return entry["real_time"] * scale


def ours(cuda_results, preset, precision, batch):
    entry = cuda_results.get(f"device/{preset}/{precision}/{batch}")
    return seconds(entry) if entry else None


def best_ours(cuda_results, preset, precision, batch):
    """(seconds, path) of our fastest device row of this preset, precision and batch over every
    path the JSON holds (the default row, /float32_stream, /bf16_residual, ...)."""
    prefix = f"device/{preset}/{precision}/"
    best = None
    for key, entry in cuda_results.items():
        if not key.startswith(prefix):
            continue
        parts = key[len(prefix):].split("/")
        if parts[-1] != str(batch):
            continue
        candidate = (seconds(entry), "/".join(parts[:-1]) or "default")
        if best is None or candidate[0] < best[0]:
            best = candidate
    return best


def ours_e2e(cuda_results, preset, precision):
    entry = cuda_results.get(f"latency_e2e/{preset}/{precision}")
    return seconds(entry) if entry else None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", required=True, help="folder with <preset>.safetensors")
    parser.add_argument("--cuda-json", help="bench_inference_cuda --benchmark_out JSON")
    parser.add_argument("--presets", default="paper,compact-128,compact-256")
    parser.add_argument("--compile", default="paper:bf16:1,paper:bf16:512,compact-128:bf16:1,compact-128:bf16:4096",
                        help="preset:precision:batch triples to also run through torch.compile (each compiles once)")
    parser.add_argument("--batches", default=",".join(map(str, BATCHES)), help="batch sizes to run")
    parser.add_argument("--precisions", default="bf16,float32", help="bf16, float32 or both")
    parser.add_argument("--out", help="write the markdown table here too")
    args = parser.parse_args()
    if not torch.cuda.is_available():
        sys.exit("torch_inference.py: no CUDA device visible to PyTorch; run it on the GPU machine")

    cuda_results = {}
    if args.cuda_json and os.path.exists(args.cuda_json):
        with open(args.cuda_json) as f:
            rows = json.load(f)["benchmarks"]
        # Single runs, or with --benchmark_repetitions the medians (which replace them).
        for b in rows:
            if b.get("run_type", "iteration") == "iteration":
                cuda_results[benchmark_key(b["name"])] = b
        for b in rows:
            if b.get("run_type") == "aggregate" and b.get("aggregate_name") == "median":
                cuda_results[benchmark_key(b.get("run_name", b["name"]))] = b
    compile_set = {tuple(s.split(":")) for s in args.compile.split(",") if s}

    card = torch.cuda.get_device_name()
    bandwidth = measure_bandwidth()
    rates = {"bf16": measure_matmul(torch.bfloat16), "float32": measure_matmul(torch.float32)}
    best_lines = []
    lines = [f"card: {card}; torch {torch.__version__}; copy bandwidth {bandwidth / 1e12:.2f} TB/s "
             f"(read + write); matmul {rates['bf16'] / 1e12:.0f} TFLOP/s bf16, "
             f"{rates['float32'] / 1e12:.1f} TFLOP/s float32 (no TF32)", "",
             "| preset | prec | batch | ours us | floor bytes us | floor flops us | eager us | compile us "
             "| graph us | eager/ours | compile/ours | graph/ours |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    print(lines[0], flush=True)

    for preset in args.presets.split(","):
        path = os.path.join(args.weights, f"{preset}.safetensors")
        if not os.path.exists(path):
            print(f"skip {preset}: {path} not found (run bench_inference_cuda with RISKSTAR_BENCH_WEIGHTS first)")
            continue
        base, _ = load_exported(path)
        cfg = base.cfg
        T, C, F, L = cfg.tokens, cfg.d_model, cfg.d_ff, cfg.n_layers
        flops = (2.0 * T * T * C if cfg.input_kind == "full" else 0.0) + \
            L * (2.0 * T * (4 * C * C + 2 * C * F) + 4.0 * T * T * C) + 2.0 * T * C
        params = sum(p.numel() for p in base.parameters())
        for precision, dtype in (("bf16", torch.bfloat16), ("float32", torch.float32)):
            if precision not in args.precisions.split(","):
                continue
            model = load_exported(path)[0].to("cuda", dtype).eval()
            weight_bytes = params * (2 if dtype == torch.bfloat16 else 4)
            for batch in [int(b) for b in args.batches.split(",")]:
                if preset == "paper" and precision == "float32" and batch > 512:
                    continue
                risk, start, goal = make_inputs(cfg, batch, dtype)
                row = {}
                with torch.inference_mode():
                    fn = lambda: model.forward_pooled(risk, start, goal)  # noqa: E731
                    row["eager"] = event_times(fn)
                    if batch in (1, 512, 4096) or preset != "paper":
                        row["graph"] = event_times(graph_replay(fn))
                    if (preset, precision, str(batch)) in compile_set:
                        began = time.perf_counter()
                        compiled = torch.compile(model.forward_pooled, dynamic=False)
                        cfn = lambda: compiled(risk, start, goal)  # noqa: E731
                        row["compile"] = event_times(cfn)
                        print(f"  compiled {preset} {precision} batch {batch} in "
                              f"{time.perf_counter() - began:.0f} s", flush=True)
                mine = ours(cuda_results, preset, precision, batch)
                floor_bytes = weight_bytes / bandwidth
                floor_flops = batch * flops / rates[precision]

                def us(v):
                    return f"{v * 1e6:.1f}" if v else "-"

                def ratio(key):
                    return f"{row[key] / mine:.2f}" if mine and row.get(key) else "-"
                line = (f"| {preset} | {precision} | {batch} | {us(mine)} | {us(floor_bytes)} | "
                        f"{us(floor_flops)} | {us(row.get('eager'))} | {us(row.get('compile'))} | "
                        f"{us(row.get('graph'))} | {ratio('eager')} | {ratio('compile')} | {ratio('graph')} |")
                lines.append(line)
                print(line, flush=True)
                best = best_ours(cuda_results, preset, precision, batch)
                if best and best[1] != "default":
                    def best_ratio(key):
                        return f"{row[key] / best[0]:.2f}" if row.get(key) else "-"
                    best_lines.append(f"| {preset} | {precision} | {batch} | {best[1]} | {us(best[0])} | "
                                      f"{best_ratio('eager')} | {best_ratio('compile')} | {best_ratio('graph')} |")
            e2e = ours_e2e(cuda_results, preset, precision)
            if e2e:
                lines.append(f"| {preset} | {precision} | 1 (end to end, host to host) | {e2e * 1e6:.1f} "
                             f"| | | | | | | | |")
            del model
            torch.cuda.empty_cache()

    if best_lines:
        lines += ["", "Where another of our paths beat the default row (same JSON):", "",
                  "| preset | precision | batch | our fastest path | ours (us) | eager / ours | compile / ours | graph / ours |",
                  "|---|---|---:|---|---:|---:|---:|---:|"] + best_lines
    table = "\n".join(lines)
    print("\n" + table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")


if __name__ == "__main__":
    main()
