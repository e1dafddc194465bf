"""Writes small dataset directories in the `riskstar dataset` format (docs/model-format.md) for the tests.

Targets are BFS hop distances to the goal over passable cells (unreachable cells hold unreachable_cap),
which is what the oracle target reduces to when safety never binds: enough structure to learn.
"""
from __future__ import annotations

import json
import os
from collections import deque

import numpy as np


def random_map(rows: int, cols: int, rng: np.random.Generator) -> np.ndarray:
    # The seed's random maps: 20% R = 0, 60% R ~ U(0, 0.01), 20% R = 1, shuffled.
    T = rows * cols
    n_zero, n_wall = T // 5, T // 5
    values = np.concatenate([np.zeros(n_zero), rng.uniform(0, 0.01, T - n_zero - n_wall), np.ones(n_wall)])
    rng.shuffle(values)
    return values.reshape(rows, cols).astype(np.float32)


def bfs_distances(grid: np.ndarray, goal: int) -> np.ndarray:
    rows, cols = grid.shape
    dist = np.full(rows * cols, -1, dtype=np.int64)
    dist[goal] = 0
    queue = deque([goal])
    while queue:
        cell = queue.popleft()
        x, y = divmod(cell, cols)
        for nx, ny in ((x, y + 1), (x + 1, y), (x - 1, y), (x, y - 1)):
            if 0 <= nx < rows and 0 <= ny < cols and grid[nx, ny] < 1.0 and dist[nx * cols + ny] < 0:
                dist[nx * cols + ny] = dist[cell] + 1
                queue.append(nx * cols + ny)
    return dist


def write_dataset(path: str, maps: int = 6, cases_per_map: int = 40, rows: int = 6, cols: int = 6,
                  seed: int = 0, unreachable_cap: float = 30.0) -> str:
    rng = np.random.default_rng(seed)
    os.makedirs(path, exist_ok=True)
    grids = np.stack([random_map(rows, cols, rng) for _ in range(maps)])
    cases, targets = [], []
    for k, grid in enumerate(grids):
        passable = np.flatnonzero(grid.reshape(-1) < 1.0)
        for _ in range(cases_per_map):
            start, goal = rng.choice(passable, size=2, replace=False)
            dist = bfs_distances(grid, int(goal)).astype(np.float32)
            target = np.where(dist < 0, unreachable_cap, np.minimum(dist, unreachable_cap - 1))
            cases.append((k, start, goal))
            targets.append(target)
    np.save(os.path.join(path, "maps.npy"), grids)
    np.save(os.path.join(path, "cases.npy"), np.asarray(cases, dtype=np.int32))
    np.save(os.path.join(path, "eps.npy"), np.full(len(cases), 0.9, dtype=np.float32))
    np.save(os.path.join(path, "targets.npy"), np.asarray(targets, dtype=np.float32))
    with open(os.path.join(path, "meta.json"), "w") as f:
        json.dump({"rows": rows, "cols": cols, "target": "bfs-synthetic", "unreachable_cap": unreachable_cap,
                   "cases": len(cases), "maps": maps, "source": "tests/python/synthetic_dataset.py",
                   "split": "train"}, f)
    return path
