"""The riskstar transformer heuristic (docs/model-format.md): configurations and the PyTorch module."""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Dict, Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

# torch 1.13 (Debian) lacks scaled_dot_product_attention; PyTorch 2.x has a fused kernel for it.
HAS_SDPA = hasattr(F, "scaled_dot_product_attention")

# Keys of the config JSON that every loader reads (docs/model-format.md); the rest is provenance.
ARCHITECTURE_KEYS = ("rows", "cols", "d_model", "n_layers", "n_heads", "d_ff", "input_kind", "norm",
                     "layer_norm_eps", "output_scale", "output_offset", "unreachable_cap")


@dataclasses.dataclass
class ModelConfig:
    rows: int = 16
    cols: int = 16
    d_model: int = 128
    n_layers: int = 3
    n_heads: int = 4
    d_ff: int = 512
    input_kind: str = "cell"   # "full": one linear over the whole risk vector (the paper); "cell": per cell
    norm: str = "pre"          # "pre" (the seed code) or "post" (the paper's text)
    dropout: float = 0.0       # training only; not needed by loaders
    layer_norm_eps: float = 1e-5
    output_scale: float = 1.0  # y = raw * output_scale + output_offset: raw outputs stay near unit scale
    output_offset: float = 0.0
    unreachable_cap: float = 64.0

    @property
    def tokens(self) -> int:
        return self.rows * self.cols

    def validate(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise ValueError(f"model config: grid {self.rows} x {self.cols} must have at least one cell")
        if self.d_model < 1 or self.n_layers < 0 or self.n_heads < 1 or self.d_ff < 1:
            raise ValueError(f"model config: d_model, n_heads, d_ff must be >= 1 and n_layers >= 0, got {self}")
        if self.d_model % self.n_heads != 0:
            raise ValueError(f"model config: d_model {self.d_model} is not divisible by n_heads {self.n_heads}; "
                             "pick n_heads that divides d_model")
        if self.input_kind not in ("full", "cell"):
            raise ValueError(f"model config: input_kind {self.input_kind!r} must be 'full' or 'cell'")
        if self.norm not in ("pre", "post"):
            raise ValueError(f"model config: norm {self.norm!r} must be 'pre' or 'post'")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"model config: dropout {self.dropout} must be in [0, 1)")

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self, **provenance: Any) -> str:
        """The config JSON of the weights file: architecture keys plus free-form provenance keys."""
        d = self.to_dict()
        d.update(provenance)
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "ModelConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        missing = [k for k in ARCHITECTURE_KEYS if k not in d]
        if missing:
            raise ValueError(f"model config: missing keys {missing}; the weights file was not written by riskstar")
        cfg = cls(**{k: v for k, v in d.items() if k in names})
        cfg.validate()
        return cfg


# Named configurations. `paper` is the seed's published size (about 111M parameters on 16 x 16).
CONFIGS: Dict[str, Dict[str, Any]] = {
    "paper": dict(d_model=864, n_layers=6, n_heads=6, d_ff=4 * 864, input_kind="full", norm="pre", dropout=0.2),
    "compact-128": dict(d_model=128, n_layers=3, n_heads=4, d_ff=512, input_kind="cell", norm="pre", dropout=0.0),
    "compact-256": dict(d_model=256, n_layers=4, n_heads=8, d_ff=1024, input_kind="cell", norm="pre", dropout=0.0),
    "tiny": dict(d_model=32, n_layers=2, n_heads=4, d_ff=64, input_kind="cell", norm="pre", dropout=0.0),
    "tiny-full": dict(d_model=16, n_layers=1, n_heads=2, d_ff=32, input_kind="full", norm="pre", dropout=0.0),
}


def make_config(name: str, **overrides: Any) -> ModelConfig:
    """A named configuration with `overrides` (None values are ignored) applied on top."""
    if name not in CONFIGS:
        raise ValueError(f"unknown model config {name!r}; choose one of {sorted(CONFIGS)}")
    d = dict(CONFIGS[name])
    d.update({k: v for k, v in overrides.items() if v is not None})
    cfg = ModelConfig(**d)
    cfg.validate()
    return cfg


class SelfAttention(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_heads = cfg.n_heads
        self.head_dim = cfg.d_model // cfg.n_heads
        self.dropout = cfg.dropout
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.proj_dropout = nn.Dropout(cfg.dropout)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        B, T, C = u.shape
        # qkv row s*C + h*D + d is part s (Q, K, V) of head h, channel d (docs/model-format.md).
        qkv = self.qkv(u).view(B, T, 3, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)  # (3, B, H, T, D)
        q, k, v = qkv[0], qkv[1], qkv[2]
        p = self.dropout if self.training else 0.0
        if HAS_SDPA:
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=p)  # (B, H, T, D)
        else:
            att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(self.head_dim))  # (B, H, T, T)
            att = F.dropout(att.softmax(dim=-1), p=p, training=self.training)
            out = att @ v
        out = out.transpose(1, 2).reshape(B, T, C)
        return self.proj_dropout(self.proj(out))


class FeedForward(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.fc1 = nn.Linear(cfg.d_model, cfg.d_ff)
        self.fc2 = nn.Linear(cfg.d_ff, cfg.d_model)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.fc2(F.relu(self.fc1(u))))


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.pre_norm = cfg.norm == "pre"
        self.ln1 = nn.LayerNorm(cfg.d_model, eps=cfg.layer_norm_eps)
        self.ln2 = nn.LayerNorm(cfg.d_model, eps=cfg.layer_norm_eps)
        self.attn = SelfAttention(cfg)
        self.ffn = FeedForward(cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.pre_norm:
            x = x + self.attn(self.ln1(x))
            return x + self.ffn(self.ln2(x))
        x = self.ln1(x + self.attn(x))
        return self.ln2(x + self.ffn(x))


class RiskTransformer(nn.Module):
    """Maps (risk (B, T), start (B,), goal (B,)) to a heuristic value per cell (B, T), in moves."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        T, C = cfg.tokens, cfg.d_model
        if cfg.input_kind == "full":
            self.input = nn.Linear(T, T * C)   # row t*C + c makes token t, channel c
        else:
            self.input = nn.Linear(2, C)       # features (r, r >= 1) of each cell
        self.start_embedding = nn.Embedding(T, C)
        self.goal_embedding = nn.Embedding(T, C)
        self.position_embedding = nn.Embedding(T, C)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(C, eps=cfg.layer_norm_eps) if cfg.norm == "pre" else None
        self.head = nn.Linear(C, T)
        self._init_weights()

    def _init_weights(self) -> None:
        # GPT-2 style: small normal weights, zero biases; embeddings at the same scale as the input stage.
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
            elif isinstance(module, nn.Embedding):
                nn.init.normal_(module.weight, std=0.02)
        # Scale the residual projections down with depth so deep pre-norm stacks start stable.
        for block in self.blocks:
            for lin in (block.attn.proj, block.ffn.fc2):
                nn.init.normal_(lin.weight, std=0.02 / math.sqrt(2 * max(1, self.cfg.n_layers)))

    def embed(self, risk: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        B, T = risk.shape
        C = self.cfg.d_model
        if self.cfg.input_kind == "full":
            x = self.input(risk).view(B, T, C)
        else:
            features = torch.stack((risk, (risk >= 1.0).to(risk.dtype)), dim=-1)  # (B, T, 2)
            x = self.input(features)
        x = x + self.start_embedding(start.long())[:, None, :] + self.goal_embedding(goal.long())[:, None, :]
        return x + self.position_embedding.weight[None, :, :]

    def encode(self, risk: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Token states after the blocks (and ln_f for pre-norm): (B, T, C)."""
        if risk.dim() != 2 or risk.shape[1] != self.cfg.tokens:
            raise ValueError(f"risk must be (B, {self.cfg.tokens}) for a {self.cfg.rows} x {self.cfg.cols} grid, "
                             f"got {tuple(risk.shape)}")
        x = self.embed(risk, start, goal)
        for block in self.blocks:
            x = block(x)
        if self.ln_f is not None:
            x = self.ln_f(x)
        return x

    def forward(self, risk: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        # The paper's output: the head on every token, then the mean over tokens.
        per_token = self.head(self.encode(risk, start, goal))  # (B, T, T)
        return per_token.mean(dim=1) * self.cfg.output_scale + self.cfg.output_offset

    def forward_pooled(self, risk: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        # Pool first (what the C++ and CUDA code do): exact, since the mean and the head commute.
        pooled = self.encode(risk, start, goal).mean(dim=1)  # (B, C)
        return self.head(pooled) * self.cfg.output_scale + self.cfg.output_offset


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def unwrap(model: nn.Module) -> nn.Module:
    """The plain RiskTransformer inside DDP and torch.compile wrappers."""
    while True:
        if hasattr(model, "module") and isinstance(model.module, nn.Module):
            model = model.module
        elif hasattr(model, "_orig_mod"):
            model = model._orig_mod
        else:
            return model
