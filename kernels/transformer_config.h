// The transformer heuristic's configuration and weights (docs/model-format.md), and the loader
// that checks a safetensors file against them: every tensor's name, shape and dtype.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "kernels/safetensors.h"

namespace riskstar {

// "full": one linear over the whole risk vector (the paper). "cell": per-cell features
// (r_t, r_t >= 1) through a (C, 2) linear (the compact models).
enum class InputKind { full, cell };
// "pre": x = x + Attn(LN1(x)), final ln_f (the paper's code). "post": x = LN1(x + Attn(x)).
enum class NormPlacement { pre, post };
// How the search combines the model's table with an admissible bound: "none", or "bfs" (every value
// raised to the cell's hop distance to the goal, which never adds an overestimate).
enum class TableFloor { none, bfs };

const char* input_kind_name(InputKind kind);
const char* norm_placement_name(NormPlacement norm);
const char* table_floor_name(TableFloor floor);
// "none" or "bfs"; InputError naming `what` and the choices otherwise.
TableFloor parse_table_floor(const std::string& name, const std::string& what);

struct TransformerConfig {
  int rows = 16;
  int cols = 16;
  int d_model = 128;  // C
  int n_layers = 3;   // L (may be 0)
  int n_heads = 4;    // H; head width D = C / H
  int d_ff = 512;     // F
  InputKind input_kind = InputKind::cell;
  NormPlacement norm = NormPlacement::pre;
  float layer_norm_eps = 1e-5f;
  float output_scale = 1.0f;   // y = (W_head pooled + b_head) * output_scale + output_offset
  float output_offset = 0.0f;
  float unreachable_cap = 64.0f;  // outputs >= unreachable_cap - 0.5 mean "cannot reach the goal"
  // Subtracted from every output before the search rounds it to an integer h (optional key,
  // default 0): a small positive offset trades a few expansions for fewer overestimates. Not part
  // of the forward pass (the kernels never see it).
  float table_offset = 0.0f;
  // Optional key, default none; chosen together with table_offset on the validation split.
  TableFloor table_floor = TableFloor::none;

  int tokens() const { return rows * cols; }       // T
  int head_dim() const { return d_model / n_heads; }  // D
};

// Parses the `config` string of `__metadata__`. Unknown keys (provenance: target, steps, ...) are
// ignored; a missing or mistyped key, or an impossible value (d_model not divisible by n_heads,
// non-positive sizes, negative n_layers, an unknown input_kind or norm, a number outside float32,
// or one of the ranges validate_transformer_config checks) throws InputError naming `source`, the
// key, the value and the range. n_layers may be 0 (input stage, ln_f and head only), as the
// training code allows.
TransformerConfig parse_transformer_config(const std::string& json_text, const std::string& source);

// The config as the JSON object string the format stores (no provenance keys).
std::string transformer_config_json(const TransformerConfig& config);

// Throws InputError naming `source` when the config is impossible (see parse_transformer_config):
// besides the sizes, layer_norm_eps and output_scale must be finite and > 0, output_offset finite,
// unreachable_cap finite and >= 2, table_offset in [-8, 8].
void validate_transformer_config(const TransformerConfig& config, const std::string& source);

// Presets used by tests and benchmarks: "paper" (full input, 6 x 864, 6 heads, FFN 4C, pre-norm,
// about 111M parameters), "compact-128" (cell input, 3 blocks, C 128, 4 heads, FFN 512, pre-norm)
// and "compact-256" (cell input, 4 blocks, C 256, 8 heads, FFN 1024, pre-norm); 16 x 16 maps.
// These match tools/train/riskstar_train/model.py CONFIGS.
// Throws InputError for another name.
TransformerConfig transformer_preset(const std::string& name);

// One tensor the format requires: its name and its shape for a config.
struct TensorSpec {
  std::string name;
  std::vector<std::size_t> shape;
};

// Every tensor a config requires, in the order of docs/model-format.md.
std::vector<TensorSpec> expected_tensors(const TransformerConfig& config);

// Total number of parameters of a config.
std::size_t parameter_count(const TransformerConfig& config);

// A model ready for inference: the config and every tensor as float32, checked against it.
struct TransformerWeights {
  TransformerConfig config;
  std::map<std::string, HostTensor> tensors;
  std::string source;  // the file it came from ("" when built in memory), for messages

  // The tensor's values; throws std::out_of_range for a name the format does not have.
  const float* data(const std::string& name) const;
  const HostTensor& tensor(const std::string& name) const;
};

// Reads and checks `path`: `__metadata__.format` must be "riskstar-transformer", version "1";
// the config must parse; each expected tensor must be present with its exact shape and an F32 or
// BF16 dtype; no other tensor may be present; every weight must be finite (check_weights_finite).
// Messages name the file, the tensor and the fix:
// "model.safetensors: tensor blocks.1.attn.qkv.weight has shape [96, 32], expected [96, 33] for
// d_model 33: the file does not match its config".
TransformerWeights load_transformer(const std::string& path);

// Checks in-memory weights the same way (used by load_transformer and by code that builds them),
// except for the values: every backend calls it, and a scan of 111M weights each time is not free.
void validate_transformer_weights(const TransformerWeights& weights);

// Throws InputError naming the file, the tensor and the first NaN or infinite element (its row and
// column for a matrix) and how many there are: one such weight makes every table NaN. One pass over
// the values (load_transformer and save_transformer call it; in-memory models are checked at their
// outputs, LearnedHeuristic::table_from_outputs).
void check_weights_finite(const TransformerWeights& weights);

// A model with random weights for tests and benchmarks: linear weights uniform in
// +-1/sqrt(fan_in) (PyTorch's default), embeddings N(0, 0.02)-like, LayerNorm weight near 1.
TransformerWeights random_transformer(const TransformerConfig& config, std::uint64_t seed);

// Writes the weights with the format's `__metadata__` (F32, or BF16 rounded).
void save_transformer(const std::string& path, const TransformerWeights& weights,
                      TensorDtype dtype = TensorDtype::f32);

}  // namespace riskstar
