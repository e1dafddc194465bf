"""Weights files (safetensors, docs/model-format.md) and golden inputs/outputs for the C++ tests."""
from __future__ import annotations

import inspect
import json
import os
import struct
import sys
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np
import torch

from .model import ModelConfig, RiskTransformer, make_config

FORMAT_NAME = "riskstar-transformer"
FORMAT_VERSION = "1"

_NUMPY_OF_DTYPE = {"F32": np.dtype("<f4"), "F64": np.dtype("<f8"), "I32": np.dtype("<i4"), "I64": np.dtype("<i8")}


def float32_to_bf16_bits(values: np.ndarray) -> np.ndarray:
    """bfloat16 bit patterns (uint16) of float32 values, rounded to nearest, ties to even."""
    bits = np.ascontiguousarray(values, dtype="<f4").view("<u4").astype(np.uint64)
    is_nan = np.isnan(values)
    rounded = (bits + 0x7FFF + ((bits >> 16) & 1)) >> 16
    out = rounded.astype(np.uint16)
    out[is_nan.reshape(out.shape)] = 0x7FC0  # a quiet NaN; rounding could turn a NaN into infinity
    return out


def bf16_bits_to_float32(bits: np.ndarray) -> np.ndarray:
    return (bits.astype("<u4") << 16).view("<f4")


def round_to_bf16(values: np.ndarray) -> np.ndarray:
    """float32 values rounded to the nearest bfloat16 (what a BF16 file stores)."""
    return bf16_bits_to_float32(float32_to_bf16_bits(np.asarray(values, dtype=np.float32)))


def write_safetensors(path: str, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str],
                      dtype: str = "F32") -> None:
    """Writes `tensors` (float arrays are stored as `dtype`: F32 or BF16) in tensor-name order.

    Layout: 8-byte little-endian header length N, N bytes of JSON, then the raw little-endian data,
    tensors back to back (the safetensors rule: no gaps), the header padded with spaces to a multiple
    of 8 bytes so the data starts 8-byte aligned.
    """
    if dtype not in ("F32", "BF16"):
        raise ValueError(f"write_safetensors: dtype {dtype!r} must be 'F32' or 'BF16'")
    header: Dict[str, Any] = {"__metadata__": {str(k): str(v) for k, v in metadata.items()}}
    blobs = []
    offset = 0
    for name in sorted(tensors):
        array = np.asarray(tensors[name])
        if array.dtype.kind == "f":
            if dtype == "BF16":
                data, stored = float32_to_bf16_bits(array.astype(np.float32)).tobytes(), "BF16"
            else:
                data, stored = np.ascontiguousarray(array, dtype="<f4").tobytes(), "F32"
        elif array.dtype.kind in "iu":
            data, stored = np.ascontiguousarray(array, dtype="<i4").tobytes(), "I32"
        else:
            raise ValueError(f"write_safetensors: tensor {name!r} has unsupported dtype {array.dtype}")
        header[name] = {"dtype": stored, "shape": list(array.shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    header_bytes = json.dumps(header, separators=(",", ":")).encode("utf-8")
    header_bytes += b" " * ((-(8 + len(header_bytes))) % 8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(header_bytes)))
        f.write(header_bytes)
        for blob in blobs:
            f.write(blob)
    os.replace(tmp, path)


def read_safetensors(path: str) -> Tuple[Dict[str, np.ndarray], Dict[str, str], Dict[str, str]]:
    """(tensors as float32/int arrays, __metadata__, dtype per tensor) of a safetensors file."""
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        raise ValueError(f"{path}: {len(raw)} bytes is too short for a safetensors file (8-byte header length)")
    (n,) = struct.unpack("<Q", raw[:8])
    if 8 + n > len(raw):
        raise ValueError(f"{path}: header length {n} runs past the end of the {len(raw)}-byte file")
    try:
        header = json.loads(raw[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: the header is not JSON ({e}); the file is not safetensors") from e
    data = memoryview(raw)[8 + n:]
    metadata = header.pop("__metadata__", {}) or {}
    tensors, dtypes = {}, {}
    for name, entry in header.items():
        begin, end = entry["data_offsets"]
        shape = tuple(entry["shape"])
        if not 0 <= begin <= end <= len(data):
            raise ValueError(f"{path}: tensor {name!r} data [{begin}, {end}) lies outside the {len(data)}-byte payload")
        chunk = bytes(data[begin:end])
        if entry["dtype"] == "BF16":
            array = bf16_bits_to_float32(np.frombuffer(chunk, dtype="<u2"))
        elif entry["dtype"] in _NUMPY_OF_DTYPE:
            array = np.frombuffer(chunk, dtype=_NUMPY_OF_DTYPE[entry["dtype"]])
        else:
            raise ValueError(f"{path}: tensor {name!r} has dtype {entry['dtype']!r}; riskstar reads F32, BF16, I32")
        count = int(np.prod(shape)) if shape else 1
        if array.size != count:
            raise ValueError(f"{path}: tensor {name!r} holds {array.size} values, its shape {shape} needs {count}")
        tensors[name] = array.reshape(shape).copy()
        dtypes[name] = entry["dtype"]
    return tensors, metadata, dtypes


def load_checkpoint(path: str) -> Dict[str, Any]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such checkpoint (train.py writes OUT/checkpoint.pt)")
    # Our own file: PyTorch 2.6+ defaults to weights_only=True, which refuses its numpy RNG arrays.
    keywords = {"weights_only": False} if "weights_only" in inspect.signature(torch.load).parameters else {}
    try:
        state = torch.load(path, map_location="cpu", **keywords)
    except Exception as error:  # unpickling fails in many ways on a damaged file
        raise ValueError(f"{path}: not a checkpoint torch can read ({type(error).__name__}: {error}); "
                         "give the checkpoint.pt that train.py wrote") from error
    missing = [key for key in ("model", "model_config") if not isinstance(state, dict) or key not in state]
    if missing:
        raise ValueError(f"{path}: not a train.py checkpoint (no {', '.join(missing)})")
    return state


def model_tensors(model: RiskTransformer) -> Dict[str, np.ndarray]:
    """The model's parameters as float32 arrays, named as docs/model-format.md lists them."""
    return {name: t.detach().cpu().float().numpy() for name, t in model.state_dict().items()}


def export_model(model: RiskTransformer, path: str, dtype: str = "F32", **provenance: Any) -> None:
    cfg = model.cfg
    metadata = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "config": cfg.to_json(**provenance)}
    write_safetensors(path, model_tensors(model), metadata, dtype=dtype)


def load_exported(path: str) -> Tuple[RiskTransformer, Dict[str, Any]]:
    """Rebuilds the model from a weights file; returns it (float32, eval mode) and the full config dict."""
    tensors, metadata, _ = read_safetensors(path)
    if metadata.get("format") != FORMAT_NAME:
        raise ValueError(f"{path}: __metadata__ format is {metadata.get('format')!r}, expected {FORMAT_NAME!r}")
    if metadata.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {metadata.get('version')!r}; this code reads {FORMAT_VERSION!r}")
    config = json.loads(metadata["config"])
    model = RiskTransformer(ModelConfig.from_dict(config))
    expected = model.state_dict()
    extra = sorted(set(tensors) - set(expected))
    missing = sorted(set(expected) - set(tensors))
    if extra or missing:
        raise ValueError(f"{path}: tensors do not match the config: missing {missing}, extra {extra}")
    for name, t in expected.items():
        if tuple(t.shape) != tensors[name].shape:
            raise ValueError(f"{path}: tensor {name!r} has shape {tensors[name].shape}, the config needs {tuple(t.shape)}")
    model.load_state_dict({k: torch.from_numpy(v.astype(np.float32)) for k, v in tensors.items()})
    return model.eval(), config


# Golden sets for the C++ loader and forward pass: small enough to commit (each well under 1 MiB).
# name -> (base config, overrides, grid, batch, weights dtype)
GOLDEN_SETS = {
    "tiny-pre-cell-16x16": ("tiny", dict(norm="pre", input_kind="cell"), (16, 16), 6, "F32"),
    "tiny-post-cell-16x16": ("tiny", dict(norm="post", input_kind="cell"), (16, 16), 6, "F32"),
    "tiny-pre-full-5x7": ("tiny-full", dict(norm="pre", input_kind="full", n_layers=2, n_heads=4), (5, 7), 5, "F32"),
    "tiny-post-full-5x7": ("tiny-full", dict(norm="post", input_kind="full", n_layers=2, n_heads=4), (5, 7), 5, "F32"),
    "tiny-pre-cell-5x7-bf16": ("tiny", dict(norm="pre", input_kind="cell", n_heads=2), (5, 7), 4, "BF16"),
    "tiny-post-full-8x8-1layer": ("tiny-full", dict(norm="post", input_kind="full", d_ff=24), (8, 8), 3, "F32"),
}


def _perturb_for_golden(model: RiskTransformer, generator: torch.Generator) -> None:
    # Random LayerNorm affines and biases, large enough that a loader mixing up any two tensors,
    # a transposed weight or a wrong qkv split gives visibly different outputs.
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=generator, dtype=p.dtype)
            if ".ln" in name or name.startswith("ln_f"):
                p.copy_((1.0 + 0.3 * noise) if name.endswith("weight") else 0.2 * noise)
            elif name.endswith("bias"):
                p.copy_(0.1 * noise)
            else:
                fan_in = p.shape[1] if p.dim() == 2 and not name.endswith("embedding.weight") else 1
                p.copy_(noise * (0.5 / fan_in ** 0.5))


def golden_inputs(rows: int, cols: int, batch: int, generator: torch.Generator):
    """Risk maps in the seed's style (about 20% zero, 60% small, 20% buildings) with starts and goals."""
    T = rows * cols
    u = torch.rand((batch, T), generator=generator, dtype=torch.float64)
    risk = torch.where(u < 0.2, torch.zeros_like(u), 0.01 * torch.rand((batch, T), generator=generator, dtype=torch.float64))
    risk = torch.where(u > 0.8, torch.ones_like(u), risk).to(torch.float32)
    starts = torch.randint(0, T, (batch,), generator=generator, dtype=torch.int32)
    goals = torch.randint(0, T, (batch,), generator=generator, dtype=torch.int32)
    goals[0] = starts[0]  # start == goal is a valid query
    goals[-1] = T - 1     # the last cell: catches an off-by-one in embedding tables
    starts[-1] = 0
    return risk, starts, goals


def write_golden(out_dir: str, name: str, seed: int = 0) -> Dict[str, str]:
    """Writes <name>.safetensors and <name>-{risk,starts,goals,outputs}.npy; returns the file paths."""
    base, overrides, (rows, cols), batch, dtype = GOLDEN_SETS[name]
    cfg = make_config(base, rows=rows, cols=cols, dropout=0.0, output_scale=2.5, output_offset=7.0,
                      unreachable_cap=40.0, **overrides)
    generator = torch.Generator().manual_seed(seed)
    model = RiskTransformer(cfg)
    _perturb_for_golden(model, generator)
    if dtype == "BF16":
        # The golden outputs are those of the weights as stored: rounded to bfloat16.
        with torch.no_grad():
            for p in model.parameters():
                p.copy_(torch.from_numpy(round_to_bf16(p.numpy())))
    os.makedirs(out_dir, exist_ok=True)
    paths = {"weights": os.path.join(out_dir, f"{name}.safetensors")}
    export_model(model, paths["weights"], dtype=dtype, golden=name, seed=seed)
    risk, starts, goals = golden_inputs(rows, cols, batch, generator)
    with torch.no_grad():
        # float64 evaluation, so the stored float32 outputs are the exact answer rounded once.
        outputs = model.double().eval()(risk.double(), starts, goals).float()
    for key, array in (("risk", risk.numpy()), ("starts", starts.numpy()), ("goals", goals.numpy()),
                       ("outputs", outputs.numpy())):
        paths[key] = os.path.join(out_dir, f"{name}-{key}.npy")
        np.save(paths[key], array)
    return paths


def write_all_goldens(out_dir: str) -> None:
    for i, name in enumerate(sorted(GOLDEN_SETS)):
        write_golden(out_dir, name, seed=1000 + i)


TABLE_FLOORS = ("none", "bfs")


def set_table_rule(path: str, offset: Optional[float] = None, floor: Optional[str] = None) -> None:
    """Rewrites how the search turns the outputs into a table (docs/model-format.md) in place:
    table_offset (moves subtracted before rounding) and table_floor ("bfs": each value raised to the
    cell's hop distance to the goal; "none" drops the key). Tensors and every other key are kept."""
    if offset is not None and not -8.0 <= offset <= 8.0:
        raise ValueError(f"table_offset {offset} must lie in [-8, 8]")
    if floor is not None and floor not in TABLE_FLOORS:
        raise ValueError(f"table_floor {floor!r} must be one of {TABLE_FLOORS}")
    tensors, metadata, dtypes = read_safetensors(path)
    if metadata.get("format") != FORMAT_NAME:
        raise ValueError(f"{path}: __metadata__ format is {metadata.get('format')!r}, expected {FORMAT_NAME!r}")
    config = json.loads(metadata["config"])
    if offset is not None:
        config["table_offset"] = offset
    if floor == "none":
        config.pop("table_floor", None)
    elif floor is not None:
        config["table_floor"] = floor
    metadata = dict(metadata, config=json.dumps(config, sort_keys=True))
    dtype = "BF16" if any(d == "BF16" for d in dtypes.values()) else "F32"
    write_safetensors(path + ".tmp", tensors, metadata, dtype=dtype)
    os.replace(path + ".tmp", path)


def main(argv: Optional[list] = None) -> int:
    # Bad input (a missing or broken checkpoint or weights file) is one line and status 2.
    try:
        return _main(argv)
    except (FileNotFoundError, ValueError) as error:
        print(f"export.py: {error}", file=sys.stderr)
        return 2


def _main(argv: Optional[list] = None) -> int:
    import argparse
    parser = argparse.ArgumentParser(
        description="Export a training checkpoint to a riskstar weights file (safetensors), or write the "
                    "golden sets for the C++ tests.")
    parser.add_argument("--checkpoint", help="checkpoint.pt written by train.py")
    parser.add_argument("--out", help="weights file to write (.safetensors)")
    parser.add_argument("--dtype", choices=("F32", "BF16"), default="F32", help="storage type of the weights")
    parser.add_argument("--goldens", metavar="DIR", help="write every golden set into DIR (tests/data/golden)")
    parser.add_argument("--table-offset", type=float,
                        help="with --weights: set the file's table_offset (moves subtracted before rounding)")
    parser.add_argument("--table-floor", choices=TABLE_FLOORS,
                        help="with --weights: set the file's table_floor (bfs: raise each value to the hop "
                             "distance to the goal)")
    parser.add_argument("--weights", help="the weights file --table-offset / --table-floor rewrite in place")
    args = parser.parse_args(argv)
    if args.table_offset is not None or args.table_floor is not None:
        if not args.weights:
            parser.error("--table-offset and --table-floor need --weights FILE.safetensors")
        set_table_rule(args.weights, args.table_offset, args.table_floor)
        print(f"{args.weights}: table_offset {args.table_offset}, table_floor {args.table_floor}"
              .replace("None", "(kept)"))
        return 0
    if args.goldens:
        write_all_goldens(args.goldens)
        print(f"wrote {len(GOLDEN_SETS)} golden sets to {args.goldens}")
        return 0
    if not (args.checkpoint and args.out):
        parser.error("give --checkpoint and --out, or --goldens DIR")
    state = load_checkpoint(args.checkpoint)
    model = RiskTransformer(ModelConfig(**state["model_config"]))
    model.load_state_dict(state["model"])
    export_model(model, args.out, dtype=args.dtype, **state.get("provenance", {}))
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes, {args.dtype})")
    return 0
