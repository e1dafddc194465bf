// Parses the model's config, lists the tensors it needs, and checks a weights file against it.
#include "kernels/transformer_config.h"

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>
#include <functional>
#include <limits>
#include <random>
#include <set>
#include <stdexcept>

#include <nlohmann/json.hpp>

#include "engine/errors.h"
#include "kernels/strict_json.h"

namespace riskstar {

namespace {

constexpr const char* kFormatName = "riskstar-transformer";
constexpr const char* kFormatVersion = "1";

// What to do about a config the loader cannot use, after the message that says why.
constexpr const char* kReexport = ": the config is corrupted; re-export the model";

int read_int(const nlohmann::json& config, const char* key, const std::string& source,
             long long smallest = 1) {
  if (!config.contains(key)) throw InputError(source + ": config has no \"" + key + "\"" + kReexport);
  const auto& value = config[key];
  if (!value.is_number_integer())
    throw InputError(source + ": config \"" + key + "\" is " + value.dump() + ", expected an integer" + kReexport);
  const auto number = value.get<long long>();
  if (number < smallest || number > (1 << 24))
    throw InputError(source + ": config \"" + key + "\" is " + value.dump() + ", expected a " +
                     (smallest > 0 ? "positive size" : "non-negative count") + " up to 2^24" + kReexport);
  return static_cast<int>(number);
}

float read_float(const nlohmann::json& config, const char* key, const std::string& source) {
  if (!config.contains(key)) throw InputError(source + ": config has no \"" + key + "\"" + kReexport);
  const auto& value = config[key];
  if (!value.is_number())
    throw InputError(source + ": config \"" + key + "\" is " + value.dump() + ", expected a number" + kReexport);
  // Narrowing a double outside float's range is undefined behaviour: refuse it first.
  const auto number = value.get<double>();
  if (!(std::abs(number) <= double(std::numeric_limits<float>::max())))
    throw InputError(source + ": config \"" + key + "\" is " + value.dump() +
                     ", outside float32's range (the model computes in float32): the config is "
                     "corrupted; re-export the model");
  return static_cast<float>(number);
}

// Index of the first NaN or infinity among `count` values, or `count`. Blocks without an early exit
// vectorise (the largest exponent field of the block), and only a flagged block is searched again.
std::size_t first_non_finite(const float* values, std::size_t count) {
  constexpr std::uint32_t kExponent = 0x7f800000u;  // all ones: NaN or infinity
  constexpr std::size_t kBlock = 4096;
  for (std::size_t first = 0; first < count; first += kBlock) {
    const std::size_t last = std::min(count, first + kBlock);
    std::uint32_t largest = 0;
    for (std::size_t i = first; i < last; ++i)
      largest = std::max(largest, std::bit_cast<std::uint32_t>(values[i]) & kExponent);
    if (largest != kExponent) continue;
    for (std::size_t i = first; i < last; ++i)
      if (!std::isfinite(values[i])) return i;
  }
  return count;
}

std::string read_string(const nlohmann::json& config, const char* key, const std::string& source) {
  if (!config.contains(key)) throw InputError(source + ": config has no \"" + key + "\"" + kReexport);
  const auto& value = config[key];
  if (!value.is_string())
    throw InputError(source + ": config \"" + key + "\" is " + value.dump() + ", expected a string" + kReexport);
  return value.get<std::string>();
}

std::string block_name(int layer, const char* rest) {
  return "blocks." + std::to_string(layer) + "." + rest;
}

}  // namespace

const char* input_kind_name(InputKind kind) { return kind == InputKind::full ? "full" : "cell"; }
const char* norm_placement_name(NormPlacement norm) {
  return norm == NormPlacement::pre ? "pre" : "post";
}

const char* table_floor_name(TableFloor floor) { return floor == TableFloor::bfs ? "bfs" : "none"; }

TableFloor parse_table_floor(const std::string& name, const std::string& what) {
  if (name == "none") return TableFloor::none;
  if (name == "bfs") return TableFloor::bfs;
  throw InputError(what + " \"" + name + "\" is not \"none\" or \"bfs\" (bfs raises each value to the hop distance to the goal)");
}

void validate_transformer_config(const TransformerConfig& config, const std::string& source) {
  const auto positive = [&](int value, const char* key) {
    if (value < 1)
      throw InputError(source + ": config \"" + key + "\" is " + std::to_string(value) +
                       ", expected a positive size" + kReexport);
  };
  positive(config.rows, "rows");
  positive(config.cols, "cols");
  positive(config.d_model, "d_model");
  if (config.n_layers < 0)
    throw InputError(source + ": config \"n_layers\" is " + std::to_string(config.n_layers) +
                     ", expected a non-negative count" + kReexport);
  positive(config.n_heads, "n_heads");
  positive(config.d_ff, "d_ff");
  // The forward pass indexes activations and W_in with 32-bit ints: keep every size inside them.
  // In double: tokens * tokens * d_model reaches 2^72, past every integer type, and a wrapped
  // product once passed this check (4096 x 4096 maps with d_model 65536 wrap to 0).
  const double tokens = double(config.rows) * config.cols;
  const double widest = std::max({3.0 * config.d_model, double(config.d_ff),
                                  config.input_kind == InputKind::full ? tokens * config.d_model : 0.0});
  if (tokens * widest >= double(1LL << 31))
    throw InputError(source + ": config is too large (" + std::to_string(config.rows) + " x " +
                     std::to_string(config.cols) + " maps, d_model " + std::to_string(config.d_model) +
                     ", d_ff " + std::to_string(config.d_ff) + "): a tensor would pass 2^31 values" +
                     kReexport);
  if (config.d_model % config.n_heads != 0)
    throw InputError(source + ": config d_model " + std::to_string(config.d_model) +
                     " is not divisible by n_heads " + std::to_string(config.n_heads) + kReexport);
  // The table's numbers (docs/model-format.md): each key, its value and the range that means something.
  const auto check = [&](const char* key, float value, bool allowed, const char* range) {
    if (!allowed)
      throw InputError(source + ": config \"" + key + "\" is " + exact_number(value) + ", expected " +
                       range + ": the config is corrupted; re-export the model");
  };
  const auto finite = [](float value) { return std::isfinite(value); };
  check("layer_norm_eps", config.layer_norm_eps,
        finite(config.layer_norm_eps) && config.layer_norm_eps > 0.0f,
        "a finite number > 0 (LayerNorm's epsilon, 1e-5 in training)");
  check("output_scale", config.output_scale, finite(config.output_scale) && config.output_scale > 0.0f,
        "a finite number > 0 (it multiplies the head's outputs: 0 makes every table constant, as "
        "training never does)");
  check("output_offset", config.output_offset, finite(config.output_offset),
        "a finite number (moves added to every output)");
  check("unreachable_cap", config.unreachable_cap,
        finite(config.unreachable_cap) && config.unreachable_cap >= 2.0f,
        "a finite number >= 2 (the dataset's target for cells that cannot reach the goal: outputs "
        "at or above unreachable_cap - 0.5 mark a cell unreachable)");
  check("table_offset", config.table_offset, std::abs(config.table_offset) <= 8.0f,
        "a number in [-8, 8] (moves subtracted before rounding)");
}

void check_weights_finite(const TransformerWeights& weights) {
  const std::string source = weights.source.empty() ? "transformer weights" : weights.source;
  for (const auto& [name, tensor] : weights.tensors) {
    const std::size_t count = tensor.values.size();
    const std::size_t at = first_non_finite(tensor.values.data(), count);
    if (at == count) continue;
    std::size_t bad = 0;  // only on the way to an error: a second pass is fine
    for (const float value : tensor.values) bad += !std::isfinite(value);
    std::string where = "element " + std::to_string(at);
    if (tensor.shape.size() == 2 && tensor.shape[1] > 0)
      where += " (row " + std::to_string(at / tensor.shape[1]) + ", column " +
               std::to_string(at % tensor.shape[1]) + ")";
    throw InputError(source + ": tensor " + name + " " + shape_string(tensor.shape) + " holds " +
                     exact_number(tensor.values[at]) + " at " + where + "; " + std::to_string(bad) +
                     " of its " + std::to_string(count) + (bad == 1 ? " values is" : " values are") +
                     " not finite, so no table would be (training diverged or the file is "
                     "corrupted): re-export the model from a checkpoint with finite weights");
  }
}

TransformerConfig parse_transformer_config(const std::string& json_text, const std::string& source) {
  const nlohmann::json config = parse_strict_json(json_text, source + ": __metadata__ config",
                                                  ": the config is corrupted; re-export the model");
  if (!config.is_object()) throw InputError(source + ": __metadata__ config is not a JSON object" + kReexport);
  TransformerConfig parsed;
  parsed.rows = read_int(config, "rows", source);
  parsed.cols = read_int(config, "cols", source);
  parsed.d_model = read_int(config, "d_model", source);
  parsed.n_layers = read_int(config, "n_layers", source, 0);  // 0: input stage and head only
  parsed.n_heads = read_int(config, "n_heads", source);
  parsed.d_ff = read_int(config, "d_ff", source);
  const auto input_kind = read_string(config, "input_kind", source);
  if (input_kind == "full") {
    parsed.input_kind = InputKind::full;
  } else if (input_kind == "cell") {
    parsed.input_kind = InputKind::cell;
  } else {
    throw InputError(source + ": config input_kind \"" + input_kind + "\" is not \"full\" or \"cell\"" + kReexport);
  }
  const auto norm = read_string(config, "norm", source);
  if (norm == "pre") {
    parsed.norm = NormPlacement::pre;
  } else if (norm == "post") {
    parsed.norm = NormPlacement::post;
  } else {
    throw InputError(source + ": config norm \"" + norm + "\" is not \"pre\" or \"post\"" + kReexport);
  }
  parsed.layer_norm_eps = read_float(config, "layer_norm_eps", source);
  parsed.output_scale = read_float(config, "output_scale", source);
  parsed.output_offset = read_float(config, "output_offset", source);
  parsed.unreachable_cap = read_float(config, "unreachable_cap", source);
  if (config.contains("table_offset")) parsed.table_offset = read_float(config, "table_offset", source);
  if (config.contains("table_floor"))
    parsed.table_floor = parse_table_floor(read_string(config, "table_floor", source), source + ": config table_floor");
  validate_transformer_config(parsed, source);
  return parsed;
}

std::string transformer_config_json(const TransformerConfig& config) {
  nlohmann::json json = {
      {"rows", config.rows},
      {"cols", config.cols},
      {"d_model", config.d_model},
      {"n_layers", config.n_layers},
      {"n_heads", config.n_heads},
      {"d_ff", config.d_ff},
      {"input_kind", input_kind_name(config.input_kind)},
      {"norm", norm_placement_name(config.norm)},
      {"layer_norm_eps", config.layer_norm_eps},
      {"output_scale", config.output_scale},
      {"output_offset", config.output_offset},
      {"unreachable_cap", config.unreachable_cap},
  };
  if (config.table_offset != 0.0f) json["table_offset"] = config.table_offset;
  if (config.table_floor != TableFloor::none) json["table_floor"] = table_floor_name(config.table_floor);
  return json.dump();
}

TransformerConfig transformer_preset(const std::string& name) {
  TransformerConfig config;  // 16 x 16, cell input, pre-norm
  if (name == "paper") {
    config.input_kind = InputKind::full;
    config.d_model = 864;
    config.n_layers = 6;
    config.n_heads = 6;
    config.d_ff = 4 * 864;
  } else if (name == "compact-128") {
    config.d_model = 128;
    config.n_layers = 3;
    config.n_heads = 4;
    config.d_ff = 512;
  } else if (name == "compact-256") {
    config.d_model = 256;
    config.n_layers = 4;
    config.n_heads = 8;
    config.d_ff = 1024;
  } else {
    throw InputError("unknown model preset \"" + name +
                     "\": use paper, compact-128 or compact-256");
  }
  return config;
}

namespace {

// Calls visit(spec) for every tensor a config requires, in the order of docs/model-format.md. A
// visitor, not a list: a corrupted n_layers of 2^24 asks for 201M tensors, and a file can hold a
// few million at most (its header is at most 100 MB), so the loader stops at the first one missing
// instead of listing them all (which took minutes and gigabytes).
void for_each_expected_tensor(const TransformerConfig& config,
                              const std::function<void(TensorSpec&&)>& visit) {
  const auto T = static_cast<std::size_t>(config.tokens());
  const auto C = static_cast<std::size_t>(config.d_model);
  const auto F = static_cast<std::size_t>(config.d_ff);
  if (config.input_kind == InputKind::full) {
    visit({"input.weight", {T * C, T}});
    visit({"input.bias", {T * C}});
  } else {
    visit({"input.weight", {C, 2}});
    visit({"input.bias", {C}});
  }
  visit({"start_embedding.weight", {T, C}});
  visit({"goal_embedding.weight", {T, C}});
  visit({"position_embedding.weight", {T, C}});
  for (int layer = 0; layer < config.n_layers; ++layer) {
    visit({block_name(layer, "ln1.weight"), {C}});
    visit({block_name(layer, "ln1.bias"), {C}});
    visit({block_name(layer, "attn.qkv.weight"), {3 * C, C}});
    visit({block_name(layer, "attn.qkv.bias"), {3 * C}});
    visit({block_name(layer, "attn.proj.weight"), {C, C}});
    visit({block_name(layer, "attn.proj.bias"), {C}});
    visit({block_name(layer, "ln2.weight"), {C}});
    visit({block_name(layer, "ln2.bias"), {C}});
    visit({block_name(layer, "ffn.fc1.weight"), {F, C}});
    visit({block_name(layer, "ffn.fc1.bias"), {F}});
    visit({block_name(layer, "ffn.fc2.weight"), {C, F}});
    visit({block_name(layer, "ffn.fc2.bias"), {C}});
  }
  if (config.norm == NormPlacement::pre) {
    visit({"ln_f.weight", {C}});
    visit({"ln_f.bias", {C}});
  }
  visit({"head.weight", {T, C}});
  visit({"head.bias", {T}});
}

}  // namespace

std::vector<TensorSpec> expected_tensors(const TransformerConfig& config) {
  std::vector<TensorSpec> specs;
  for_each_expected_tensor(config, [&specs](TensorSpec&& spec) { specs.push_back(std::move(spec)); });
  return specs;
}

std::size_t parameter_count(const TransformerConfig& config) {
  std::size_t total = 0;
  for (const auto& spec : expected_tensors(config)) {
    std::size_t count = 1;
    for (auto extent : spec.shape) count *= extent;
    total += count;
  }
  return total;
}

const HostTensor& TransformerWeights::tensor(const std::string& name) const {
  const auto found = tensors.find(name);
  if (found == tensors.end())
    throw std::out_of_range("transformer weights have no tensor " + name);
  return found->second;
}

const float* TransformerWeights::data(const std::string& name) const {
  return tensor(name).values.data();
}

void validate_transformer_weights(const TransformerWeights& weights) {
  const std::string source = weights.source.empty() ? "transformer weights" : weights.source;
  const auto& config = weights.config;
  validate_transformer_config(config, source);
  const std::string config_words =
      std::string(" for input_kind ") + input_kind_name(config.input_kind) + ", " +
      std::to_string(config.rows) + " x " + std::to_string(config.cols) + " maps, d_model " +
      std::to_string(config.d_model) + ", d_ff " + std::to_string(config.d_ff);
  std::size_t expected_count = 0;
  for_each_expected_tensor(config, [&](TensorSpec&& spec) {
    ++expected_count;
    const auto found = weights.tensors.find(spec.name);
    if (found == weights.tensors.end())
      throw InputError(source + ": tensor " + spec.name + " is missing (shape " +
                       shape_string(spec.shape) + " expected" + config_words +
                       "): the file does not match its config; re-export the model");
    const auto& tensor = found->second;
    if (tensor.shape != spec.shape)
      throw InputError(source + ": tensor " + spec.name + " has shape " +
                       shape_string(tensor.shape) + ", expected " + shape_string(spec.shape) +
                       config_words + ": the file does not match its config; re-export the model");
    if (tensor.values.size() != tensor.elements())
      throw InputError(source + ": tensor " + spec.name + " holds " +
                       std::to_string(tensor.values.size()) + " values for shape " +
                       shape_string(tensor.shape));
  });
  // Every expected tensor is there (their names are distinct), so only a larger count leaves
  // extras, and then the expected names are fewer than the file's.
  if (weights.tensors.size() == expected_count) return;
  std::set<std::string> expected_names;
  for_each_expected_tensor(config, [&](TensorSpec&& spec) { expected_names.insert(std::move(spec.name)); });
  for (const auto& [name, tensor] : weights.tensors) {
    if (!expected_names.count(name))
      throw InputError(source + ": unexpected tensor " + name + " (shape " +
                       shape_string(tensor.shape) + ") is not part of a " +
                       input_kind_name(config.input_kind) + "-input " +
                       norm_placement_name(config.norm) + "-norm model with " +
                       std::to_string(config.n_layers) +
                       " blocks: the file does not match its config (wrong n_layers or norm?); "
                       "re-export the model");
  }
}

TransformerWeights load_transformer(const std::string& path) {
  SafetensorsFile file = read_safetensors(path);
  const auto metadata_value = [&](const char* key) -> const std::string& {
    const auto found = file.metadata.find(key);
    if (found == file.metadata.end())
      throw InputError(path + ": __metadata__ has no \"" + key +
                       "\": not a riskstar model (export it with tools/train/export.py)");
    return found->second;
  };
  if (metadata_value("format") != kFormatName)
    throw InputError(path + ": __metadata__ format is \"" + metadata_value("format") +
                     "\", expected \"" + kFormatName + "\": not a riskstar model (export it with tools/train/export.py)");
  if (metadata_value("version") != kFormatVersion)
    throw InputError(path + ": format version \"" + metadata_value("version") +
                     "\" is not supported (this build reads version " + kFormatVersion +
                     "): re-export the model or update riskstar");
  TransformerWeights weights;
  weights.config = parse_transformer_config(metadata_value("config"), path);
  weights.tensors = std::move(file.tensors);
  weights.source = path;
  // Dtypes were checked by the reader: only F32 and BF16 get this far.
  validate_transformer_weights(weights);
  check_weights_finite(weights);  // here, not in validate: that runs again in every backend
  return weights;
}

TransformerWeights random_transformer(const TransformerConfig& config, std::uint64_t seed) {
  validate_transformer_config(config, "random transformer");
  std::mt19937_64 generator(seed);
  TransformerWeights weights;
  weights.config = config;
  const auto specs = expected_tensors(config);
  std::map<std::string, std::vector<std::size_t>> shapes;
  for (const auto& spec : specs) shapes[spec.name] = spec.shape;
  for (const auto& spec : specs) {
    HostTensor tensor;
    tensor.shape = spec.shape;
    tensor.values.resize(tensor.elements());
    const auto ends_with = [&](const char* suffix) {
      const std::string text(suffix);
      return spec.name.size() >= text.size() &&
             spec.name.compare(spec.name.size() - text.size(), text.size(), text) == 0;
    };
    const bool is_norm = spec.name.find("ln") != std::string::npos;
    const bool is_embedding = spec.name.find("embedding") != std::string::npos;
    float low = 0.0f;
    float high = 0.0f;
    if (is_norm && ends_with(".weight")) {
      low = 0.8f;  // near 1 but not exactly, so a dropped affine weight shows up in tests
      high = 1.2f;
    } else if (is_norm) {
      low = -0.1f;
      high = 0.1f;
    } else if (is_embedding) {
      low = -0.05f;
      high = 0.05f;
    } else {
      // nn.Linear's default: uniform in +-1/sqrt(fan_in), for weight and bias alike.
      const std::string weight_name =
          ends_with(".bias") ? spec.name.substr(0, spec.name.size() - 4) + "weight" : spec.name;
      const std::size_t fan_in = shapes.at(weight_name)[1];
      high = 1.0f / std::sqrt(static_cast<float>(fan_in));
      low = -high;
    }
    std::uniform_real_distribution<float> uniform(low, high);
    for (auto& value : tensor.values) value = uniform(generator);
    weights.tensors.emplace(spec.name, std::move(tensor));
  }
  return weights;
}

void save_transformer(const std::string& path, const TransformerWeights& weights, TensorDtype dtype) {
  validate_transformer_weights(weights);
  check_weights_finite(weights);
  const std::map<std::string, std::string> metadata = {
      {"format", kFormatName},
      {"version", kFormatVersion},
      {"config", transformer_config_json(weights.config)},
  };
  write_safetensors(path, weights.tensors, metadata, dtype);
}

}  // namespace riskstar
