"""Reads a `riskstar dataset` directory (docs/model-format.md) into tensors and serves batches by case index.

Millions of cases: the maps (k, T) and the case table (N, 3) live on the training device; the targets
(N, T) are memory-mapped and gathered per batch (through pinned buffers on CUDA), or copied to the GPU
whole when they fit. No per-case Python objects are made.
"""
from __future__ import annotations

import json
import os
from typing import Dict, Optional, Tuple

import numpy as np
import torch

REQUIRED_FILES = ("maps.npy", "cases.npy", "targets.npy", "meta.json")


class CaseDataset:
    def __init__(self, path: str, device: torch.device, targets_on_device: str = "auto"):
        missing = [f for f in REQUIRED_FILES if not os.path.exists(os.path.join(path, f))]
        if missing:
            raise FileNotFoundError(f"{path}: not a riskstar dataset directory, missing {missing} "
                                    "(write one with `riskstar dataset`)")
        self.path = path
        self.device = device
        with open(os.path.join(path, "meta.json")) as f:
            self.meta: Dict = json.load(f)
        maps = np.load(os.path.join(path, "maps.npy"))
        if maps.ndim != 3:
            raise ValueError(f"{path}/maps.npy: shape {maps.shape}, expected (maps, rows, cols)")
        self.rows, self.cols = int(maps.shape[1]), int(maps.shape[2])
        for key, value in (("rows", self.rows), ("cols", self.cols)):
            if key in self.meta and int(self.meta[key]) != value:
                raise ValueError(f"{path}: meta.json {key} = {self.meta[key]} but maps.npy has {value}")
        bad = np.argwhere(~((maps >= 0) & (maps <= 1)))
        if len(bad):
            i, x, y = bad[0]
            raise ValueError(f"{path}/maps.npy: value {maps[i, x, y]} at map {i} ({x}, {y}) is outside [0, 1]")
        self.tokens = self.rows * self.cols
        cases = np.load(os.path.join(path, "cases.npy"))
        if cases.ndim != 2 or cases.shape[1] != 3:
            raise ValueError(f"{path}/cases.npy: shape {cases.shape}, expected (cases, 3)")
        self._check_range(cases[:, 0], len(maps), "map index")
        self._check_range(cases[:, 1], self.tokens, "start cell")
        self._check_range(cases[:, 2], self.tokens, "goal cell")
        self.targets_host = np.load(os.path.join(path, "targets.npy"), mmap_mode="r")
        if self.targets_host.shape != (len(cases), self.tokens):
            raise ValueError(f"{path}/targets.npy: shape {self.targets_host.shape}, expected "
                             f"({len(cases)}, {self.tokens}) to match cases.npy and maps.npy")
        if self.targets_host.dtype != np.float32:
            raise ValueError(f"{path}/targets.npy: dtype {self.targets_host.dtype}, expected float32")
        head = np.asarray(self.targets_host[: min(len(cases), 4096)])
        if not np.isfinite(head).all():
            raise ValueError(f"{path}/targets.npy: non-finite targets; unreachable cells must hold unreachable_cap")
        self.unreachable_cap = float(self.meta.get("unreachable_cap", float(head.max()) if head.size else 64.0))
        self.size = len(cases)
        self.maps = torch.from_numpy(np.ascontiguousarray(maps.reshape(len(maps), self.tokens), dtype=np.float32)).to(device)
        self.cases = torch.from_numpy(np.ascontiguousarray(cases, dtype=np.int64)).to(device)
        self.targets_device: Optional[torch.Tensor] = None
        if self._want_targets_on_device(targets_on_device):
            self.targets_device = self._copy_targets_to_device()
        self._pinned = []
        self._pinned_events = []
        self._next_pinned = 0

    @staticmethod
    def _check_range(values: np.ndarray, limit: int, what: str) -> None:
        bad = np.flatnonzero((values < 0) | (values >= limit))
        if len(bad):
            raise ValueError(f"cases.npy: case {bad[0]} has {what} {values[bad[0]]}, outside [0, {limit})")

    def _want_targets_on_device(self, mode: str) -> bool:
        if mode not in ("auto", "yes", "no"):
            raise ValueError(f"targets_on_device {mode!r} must be auto, yes or no")
        if mode != "auto":
            return mode == "yes"
        if self.device.type != "cuda":
            return False  # on CPU the memory map already is host memory
        free, _ = torch.cuda.mem_get_info(self.device)
        return self.targets_host.nbytes < 0.4 * free

    def _copy_targets_to_device(self) -> torch.Tensor:
        out = torch.empty((self.size, self.tokens), dtype=torch.float32, device=self.device)
        rows_per_chunk = max(1, (256 << 20) // (4 * self.tokens))
        for begin in range(0, self.size, rows_per_chunk):
            end = min(self.size, begin + rows_per_chunk)
            out[begin:end].copy_(torch.from_numpy(np.array(self.targets_host[begin:end])))  # a writable copy
        return out

    def target_sample(self, count: int, seed: int) -> np.ndarray:
        """Up to `count` target rows chosen at random (for output_scale / output_offset)."""
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(self.size, size=min(count, self.size), replace=False))
        return np.asarray(self.targets_host[idx])

    def batch(self, idx: np.ndarray) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(risk (B, T), start (B,), goal (B,), target (B, T)) on the device for case indices `idx`."""
        idx = np.sort(np.asarray(idx, dtype=np.int64))  # ascending: memory-map reads in file order
        idx_device = torch.from_numpy(idx).to(self.device, non_blocking=True)
        case = self.cases[idx_device]
        risk = self.maps[case[:, 0]]
        if self.targets_device is not None:
            target = self.targets_device[idx_device]
        else:
            target = self._gather_host_targets(idx)
        return risk, case[:, 1], case[:, 2], target

    def _gather_host_targets(self, idx: np.ndarray) -> torch.Tensor:
        if self.device.type != "cuda":
            return torch.from_numpy(self.targets_host[idx])
        # Two pinned staging buffers in turn; an event guards each against reuse before its copy is done.
        if not self._pinned or self._pinned[0].shape[0] < len(idx):
            self._pinned = [torch.empty((len(idx), self.tokens), dtype=torch.float32).pin_memory() for _ in range(2)]
            self._pinned_events = [None, None]
        slot = self._next_pinned
        self._next_pinned ^= 1
        if self._pinned_events[slot] is not None:
            self._pinned_events[slot].synchronize()
        staging = self._pinned[slot][: len(idx)]
        np.take(self.targets_host, idx, axis=0, out=staging.numpy())
        target = staging.to(self.device, non_blocking=True)
        event = torch.cuda.Event()
        event.record()
        self._pinned_events[slot] = event
        return target


class ShardedBatches:
    """Global batches of a seeded per-epoch permutation; rank r takes slice r of each (like DistributedSampler).

    The batch of step s is a function of (seed, s) alone, so a resumed run sees the same data and N ranks
    together see exactly the global batch one process would.
    """

    def __init__(self, size: int, global_batch: int, rank: int, world: int, seed: int):
        if global_batch % world != 0:
            raise ValueError(f"batch size {global_batch} must be divisible by the number of processes {world}")
        if size < global_batch:
            raise ValueError(f"the training set has {size} cases, fewer than one batch of {global_batch}; "
                             "lower --batch-size or generate more cases")
        self.size, self.global_batch, self.rank, self.world, self.seed = size, global_batch, rank, world, seed
        self.local_batch = global_batch // world
        self.batches_per_epoch = size // global_batch  # the incomplete last batch is dropped
        self._epoch = -1
        self._perm = None

    def indices(self, step: int) -> np.ndarray:
        epoch, b = divmod(step, self.batches_per_epoch)
        if epoch != self._epoch:
            self._perm = np.random.default_rng([self.seed, epoch]).permutation(self.size)
            self._epoch = epoch
        g = self._perm[b * self.global_batch:(b + 1) * self.global_batch]
        return g[self.rank * self.local_batch:(self.rank + 1) * self.local_batch]


def shard_range(size: int, rank: int, world: int) -> Tuple[int, int]:
    """Contiguous [begin, end) share of `size` items for `rank` (validation)."""
    per = (size + world - 1) // world
    return min(size, rank * per), min(size, (rank + 1) * per)
