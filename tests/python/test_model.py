"""The PyTorch model against docs/model-format.md: tensor names and shapes, sizes, qkv layout, pooling."""
import math

import pytest
import torch
import torch.nn.functional as F

from riskstar_train.model import (CONFIGS, ModelConfig, RiskTransformer, count_parameters, make_config)


def expected_shapes(cfg: ModelConfig):
    T, C, Fd = cfg.tokens, cfg.d_model, cfg.d_ff
    shapes = {
        "input.weight": (T * C, T) if cfg.input_kind == "full" else (C, 2),
        "input.bias": (T * C,) if cfg.input_kind == "full" else (C,),
        "start_embedding.weight": (T, C), "goal_embedding.weight": (T, C), "position_embedding.weight": (T, C),
        "head.weight": (T, C), "head.bias": (T,),
    }
    for i in range(cfg.n_layers):
        b = f"blocks.{i}."
        shapes.update({b + "ln1.weight": (C,), b + "ln1.bias": (C,), b + "ln2.weight": (C,), b + "ln2.bias": (C,),
                       b + "attn.qkv.weight": (3 * C, C), b + "attn.qkv.bias": (3 * C,),
                       b + "attn.proj.weight": (C, C), b + "attn.proj.bias": (C,),
                       b + "ffn.fc1.weight": (Fd, C), b + "ffn.fc1.bias": (Fd,),
                       b + "ffn.fc2.weight": (C, Fd), b + "ffn.fc2.bias": (C,)})
    if cfg.norm == "pre":
        shapes.update({"ln_f.weight": (C,), "ln_f.bias": (C,)})
    return shapes


@pytest.mark.parametrize("norm", ["pre", "post"])
@pytest.mark.parametrize("input_kind", ["full", "cell"])
def test_tensor_names_and_shapes_follow_the_format(norm, input_kind):
    cfg = make_config("tiny", rows=5, cols=7, norm=norm, input_kind=input_kind)
    model = RiskTransformer(cfg)
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == expected_shapes(cfg)


def test_paper_config_has_about_111m_parameters():
    cfg = make_config("paper")
    assert (cfg.d_model, cfg.n_layers, cfg.n_heads, cfg.d_ff, cfg.input_kind, cfg.norm, cfg.dropout) == \
        (864, 6, 6, 4 * 864, "full", "pre", 0.2)
    shapes = expected_shapes(cfg)
    analytic = sum(math.prod(s) for s in shapes.values())
    model = RiskTransformer(cfg)
    assert count_parameters(model) == analytic
    assert 110e6 < analytic < 112e6  # DESIGN.md: about 111M, 57M of them in the input linear
    assert 56e6 < math.prod(shapes["input.weight"]) < 58e6


def test_compact_configs_fit_in_16_mib_as_float32():
    for name in ("compact-128", "compact-256"):
        assert count_parameters(RiskTransformer(make_config(name))) * 4 < 16 * 2 ** 20


@pytest.mark.parametrize("norm", ["pre", "post"])
@pytest.mark.parametrize("input_kind", ["full", "cell"])
def test_per_token_head_then_mean_equals_pool_first(norm, input_kind):
    torch.manual_seed(0)
    cfg = make_config("tiny", rows=4, cols=6, norm=norm, input_kind=input_kind, output_scale=3.0, output_offset=5.0)
    model = RiskTransformer(cfg).eval()
    risk = torch.rand(7, cfg.tokens)
    risk[:, ::5] = 1.0
    start, goal = torch.randint(0, cfg.tokens, (7,)), torch.randint(0, cfg.tokens, (7,))
    with torch.no_grad():
        y32, p32 = model(risk, start, goal), model.forward_pooled(risk, start, goal)
        model64 = model.double()
        y64, p64 = model64(risk.double(), start, goal), model64.forward_pooled(risk.double(), start, goal)
    assert y32.shape == (7, cfg.tokens)
    assert torch.allclose(y64, p64, rtol=0, atol=1e-12)
    assert torch.allclose(y32, p32, rtol=0, atol=1e-5)
    assert y64.std() > 0.01  # outputs vary: the comparison is not between constants


def reference_attention(block_attn, u, n_heads):
    """Attention written from docs/model-format.md alone: qkv rows [0, C) Q, [C, 2C) K, [2C, 3C) V."""
    W, b = block_attn.qkv.weight, block_attn.qkv.bias
    C = u.shape[-1]
    D = C // n_heads
    qkv = u @ W.T + b
    heads = []
    for h in range(n_heads):
        q = qkv[..., h * D:(h + 1) * D]
        k = qkv[..., C + h * D:C + (h + 1) * D]
        v = qkv[..., 2 * C + h * D:2 * C + (h + 1) * D]
        heads.append(torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(D), dim=-1) @ v)
    return torch.cat(heads, dim=-1) @ block_attn.proj.weight.T + block_attn.proj.bias


def test_attention_uses_the_documented_qkv_layout():
    torch.manual_seed(1)
    cfg = make_config("tiny", rows=3, cols=5, n_heads=4)
    model = RiskTransformer(cfg).double().eval()
    for p in model.parameters():
        p.data.normal_()
    u = torch.randn(2, cfg.tokens, cfg.d_model, dtype=torch.float64)
    with torch.no_grad():
        got = model.blocks[0].attn(u)
        want = reference_attention(model.blocks[0].attn, u, cfg.n_heads)
    assert torch.allclose(got, want, atol=1e-10)


def test_input_stage_full_maps_row_t_c_to_token_t_channel_c():
    cfg = make_config("tiny-full", rows=2, cols=3)
    model = RiskTransformer(cfg).double()
    with torch.no_grad():
        for emb in (model.start_embedding, model.goal_embedding, model.position_embedding):
            emb.weight.zero_()
        model.input.weight.zero_()
        model.input.bias.zero_()
        model.input.weight[4 * cfg.d_model + 3, 1] = 2.0  # token 4, channel 3 reads risk[1]
        risk = torch.zeros(1, cfg.tokens, dtype=torch.float64)
        risk[0, 1] = 0.5
        x = model.embed(risk, torch.tensor([0]), torch.tensor([0]))
    assert x[0, 4, 3] == 1.0 and x.abs().sum() == 1.0


def test_bad_configs_are_rejected_with_a_reason():
    with pytest.raises(ValueError, match="not divisible"):
        make_config("tiny", d_model=30, n_heads=4)
    with pytest.raises(ValueError, match="input_kind"):
        make_config("tiny", input_kind="patch")
    with pytest.raises(ValueError, match="unknown model config"):
        make_config("huge")
    with pytest.raises(ValueError, match="risk must be"):
        RiskTransformer(make_config("tiny", rows=4, cols=4))(torch.zeros(1, 15), torch.tensor([0]), torch.tensor([0]))


def test_every_named_config_builds():
    for name in CONFIGS:
        if name != "paper":
            assert count_parameters(RiskTransformer(make_config(name))) > 0


@pytest.mark.skipif(not hasattr(F, "scaled_dot_product_attention"), reason="torch without scaled_dot_product_attention")
def test_fused_attention_matches_the_explicit_softmax():
    torch.manual_seed(2)
    cfg = make_config("tiny", rows=4, cols=4)
    model = RiskTransformer(cfg).double().eval()
    u = torch.randn(3, cfg.tokens, cfg.d_model, dtype=torch.float64)
    with torch.no_grad():
        assert torch.allclose(model.blocks[0].attn(u), reference_attention(model.blocks[0].attn, u, cfg.n_heads), atol=1e-10)
