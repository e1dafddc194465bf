"""Weights files: our safetensors writer and reader, the metadata, BF16, and the committed golden sets."""
import json
import os
import struct

import numpy as np
import pytest
import torch

from riskstar_train.export import (GOLDEN_SETS, bf16_bits_to_float32, export_model, float32_to_bf16_bits,
                                   load_exported, read_safetensors, set_table_rule, write_golden,
                                   write_safetensors)
from riskstar_train.model import ARCHITECTURE_KEYS, RiskTransformer, make_config

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
GOLDEN_DIR = os.path.join(REPO, "tests", "data", "golden")


def tiny_model(**overrides):
    torch.manual_seed(3)
    model = RiskTransformer(make_config("tiny", rows=5, cols=7, output_scale=2.0, output_offset=4.0, **overrides))
    for p in model.parameters():
        p.data.normal_(0, 0.3)
    return model.eval()


def raw_header(path):
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    return raw, n, json.loads(raw[8:8 + n])


@pytest.mark.parametrize("norm", ["pre", "post"])
def test_export_round_trip_is_exact_in_f32(tmp_path, norm):
    model = tiny_model(norm=norm)
    path = str(tmp_path / "m.safetensors")
    export_model(model, path, steps=12, target="oracle")
    tensors, metadata, dtypes = read_safetensors(path)
    assert set(tensors) == set(model.state_dict())
    assert set(dtypes.values()) == {"F32"}
    for name, t in model.state_dict().items():
        assert np.array_equal(tensors[name], t.numpy()), name
    assert metadata["format"] == "riskstar-transformer" and metadata["version"] == "1"
    config = json.loads(metadata["config"])
    assert all(k in config for k in ARCHITECTURE_KEYS)
    assert config["norm"] == norm and config["steps"] == 12 and config["target"] == "oracle"
    reloaded, _ = load_exported(path)
    x = torch.rand(3, 35)
    s, g = torch.tensor([0, 4, 34]), torch.tensor([1, 2, 3])
    with torch.no_grad():
        assert torch.equal(reloaded(x, s, g), model(x, s, g))


def test_file_layout_is_safetensors(tmp_path):
    path = str(tmp_path / "m.safetensors")
    export_model(tiny_model(), path)
    raw, n, header = raw_header(path)
    assert (8 + n) % 8 == 0  # data starts 8-byte aligned
    entries = sorted((v["data_offsets"], k) for k, v in header.items() if k != "__metadata__")
    # Tensors back to back from offset 0 to the end of the file, as safetensors requires.
    assert entries[0][0][0] == 0 and entries[-1][0][1] == len(raw) - 8 - n
    for (a, _), (b, _) in zip(entries, entries[1:]):
        assert a[1] == b[0]


def test_bf16_export_stores_rounded_halves(tmp_path):
    model = tiny_model()
    path = str(tmp_path / "m16.safetensors")
    export_model(model, path, dtype="BF16")
    tensors, _, dtypes = read_safetensors(path)
    assert set(dtypes.values()) == {"BF16"}
    w = model.state_dict()["blocks.0.ffn.fc1.weight"].numpy()
    got = tensors["blocks.0.ffn.fc1.weight"]
    assert np.all(np.abs(got - w) <= np.abs(w) * 2.0 ** -8)  # half an ulp of an 8-bit significand
    export_model(model, str(tmp_path / "m32.safetensors"), dtype="F32")
    data16 = os.path.getsize(path) - raw_header(path)[1]
    data32 = os.path.getsize(tmp_path / "m32.safetensors") - raw_header(str(tmp_path / "m32.safetensors"))[1]
    assert data16 - 8 == (data32 - 8) // 2  # two bytes a value instead of four


def test_bf16_rounding_is_to_nearest_even():
    values = np.array([1.0, 1.0 + 2 ** -8, 1.0 + 3 * 2 ** -8, -2.5, 0.0, np.inf, np.nan], dtype=np.float32)
    bits = float32_to_bf16_bits(values)
    # 1 + 2^-8 is a tie between 1 and 1 + 2^-7: even is 1; 1 + 3*2^-8 ties to 1 + 2^-6 (even)
    assert bits[:6].tolist() == [0x3F80, 0x3F80, 0x3F82, 0xC020, 0x0000, 0x7F80]
    assert np.isnan(bf16_bits_to_float32(bits)[6])


def test_reader_rejects_broken_files(tmp_path):
    path = str(tmp_path / "m.safetensors")
    export_model(tiny_model(), path)
    raw = open(path, "rb").read()
    (tmp_path / "short").write_bytes(raw[:5])
    with pytest.raises(ValueError, match="too short"):
        read_safetensors(str(tmp_path / "short"))
    (tmp_path / "trunc").write_bytes(raw[: len(raw) - 4])
    with pytest.raises(ValueError, match="outside"):
        read_safetensors(str(tmp_path / "trunc"))
    (tmp_path / "junk").write_bytes(struct.pack("<Q", 4) + b"\xff\xfe{x")
    with pytest.raises(ValueError, match="not JSON"):
        read_safetensors(str(tmp_path / "junk"))
    tensors, metadata, _ = read_safetensors(path)
    tensors["extra.weight"] = np.zeros(3, dtype=np.float32)
    write_safetensors(str(tmp_path / "extra"), tensors, metadata)
    with pytest.raises(ValueError, match="extra"):
        load_exported(str(tmp_path / "extra"))


def test_cross_check_with_the_safetensors_package(tmp_path):
    st = pytest.importorskip("safetensors.numpy")
    path = str(tmp_path / "m.safetensors")
    model = tiny_model()
    export_model(model, path)
    loaded = st.load_file(path)
    for name, t in model.state_dict().items():
        assert np.array_equal(loaded[name], t.numpy())
    # and the other direction: a file written by the package reads back through our reader
    other = str(tmp_path / "theirs.safetensors")
    st.save_file({k: v.numpy() for k, v in model.state_dict().items()}, other, metadata={"format": "x"})
    tensors, metadata, _ = read_safetensors(other)
    assert metadata == {"format": "x"} and np.array_equal(tensors["head.weight"], model.head.weight.detach().numpy())


@pytest.mark.parametrize("name", sorted(GOLDEN_SETS))
def test_committed_golden_sets_match_the_model(tmp_path, name):
    weights = os.path.join(GOLDEN_DIR, f"{name}.safetensors")
    model, config = load_exported(weights)
    arrays = {k: np.load(os.path.join(GOLDEN_DIR, f"{name}-{k}.npy")) for k in ("risk", "starts", "goals", "outputs")}
    assert arrays["risk"].dtype == np.float32 and arrays["outputs"].dtype == np.float32
    assert arrays["starts"].dtype == np.int32 and arrays["goals"].dtype == np.int32
    T = config["rows"] * config["cols"]
    assert arrays["risk"].shape == arrays["outputs"].shape == (len(arrays["starts"]), T)
    with torch.no_grad():
        y = model(torch.from_numpy(arrays["risk"]), torch.from_numpy(arrays["starts"]), torch.from_numpy(arrays["goals"]))
    assert np.max(np.abs(y.numpy() - arrays["outputs"])) < 1e-4
    # Regenerating gives the same files: the goldens are reproducible from the code.
    fresh = write_golden(str(tmp_path), name, seed=1000 + sorted(GOLDEN_SETS).index(name))
    assert open(fresh["weights"], "rb").read() == open(weights, "rb").read()
    assert np.array_equal(np.load(fresh["outputs"]), arrays["outputs"])
    assert sum(os.path.getsize(p) for p in fresh.values()) < 2 ** 20


def test_set_table_rule_rewrites_only_its_keys(tmp_path):
    path = str(tmp_path / "m.safetensors")
    export_model(tiny_model(), path, steps=3)
    before, meta_before, _ = read_safetensors(path)
    set_table_rule(path, offset=0.5)
    after, meta_after, _ = read_safetensors(path)
    assert sorted(before) == sorted(after) and all(np.array_equal(before[k], after[k]) for k in before)
    config_before, config_after = json.loads(meta_before["config"]), json.loads(meta_after["config"])
    assert config_after.pop("table_offset") == 0.5 and config_after == config_before
    set_table_rule(path, floor="bfs")  # the offset stays
    config = json.loads(read_safetensors(path)[1]["config"])
    assert config["table_floor"] == "bfs" and config["table_offset"] == 0.5
    set_table_rule(path, floor="none")  # none is the default: the key goes
    assert "table_floor" not in json.loads(read_safetensors(path)[1]["config"])
    with pytest.raises(ValueError, match="must lie in"):
        set_table_rule(path, offset=9.0)
    with pytest.raises(ValueError, match="table_floor 'max'"):
        set_table_rule(path, floor="max")
