// The safetensors reader and the transformer loader: good files round-trip, and every kind of bad
// file (truncated, wrong header, bad JSON, missing/extra tensor, wrong shape or dtype) is rejected
// with a message that names the file, the tensor and what is wrong.
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include <gtest/gtest.h>

#include "test_support.h"

#include "engine/errors.h"
#include "kernels/safetensors.h"
#include "kernels/transformer_config.h"

namespace riskstar {
namespace {

using test_support::error_of;

std::string temp_path(const std::string& name) {
  return (std::filesystem::path(testing::TempDir()) / ("riskstar-st-" + name)).string();
}

std::string read_bytes(const std::string& path) {
  std::ifstream file(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(file), {});
}

void write_bytes(const std::string& path, const std::string& bytes) {
  std::ofstream file(path, std::ios::binary | std::ios::trunc);
  file.write(bytes.data(), std::streamsize(bytes.size()));
}

// A safetensors file from a header text and a data section, header length as given.
std::string raw_file(const std::string& header, const std::string& data,
                     std::uint64_t header_length) {
  std::string bytes(8, '\0');
  std::memcpy(bytes.data(), &header_length, 8);
  return bytes + header + data;
}
std::string raw_file(const std::string& header, const std::string& data) {
  return raw_file(header, data, header.size());
}

TransformerConfig small_config() {
  TransformerConfig config;
  config.rows = 4;
  config.cols = 5;
  config.d_model = 8;
  config.n_layers = 2;
  config.n_heads = 2;
  config.d_ff = 12;
  return config;
}

TEST(Safetensors, RoundTripsF32ExactlyAndBf16ToNearest) {
  std::map<std::string, HostTensor> tensors;
  tensors["a"] = {{2, 3}, {1.0f, -2.5f, 3.25f, 0.1f, 1e-3f, 7.0f}, TensorDtype::f32};
  tensors["b"] = {{1}, {42.0f}, TensorDtype::f32};
  const auto path = temp_path("roundtrip.safetensors");
  write_safetensors(path, tensors, {{"k", "v"}});
  const auto file = read_safetensors(path);
  EXPECT_EQ(file.metadata.at("k"), "v");
  ASSERT_EQ(file.tensors.size(), 2u);
  EXPECT_EQ(file.tensors.at("a").shape, (std::vector<std::size_t>{2, 3}));
  EXPECT_EQ(file.tensors.at("a").values, tensors["a"].values);
  EXPECT_EQ(file.tensors.at("a").stored_dtype, TensorDtype::f32);

  write_safetensors(path, tensors, {}, TensorDtype::bf16);
  const auto rounded = read_safetensors(path);
  EXPECT_EQ(rounded.tensors.at("a").stored_dtype, TensorDtype::bf16);
  // bfloat16 keeps 8 significant bits: values exact in it survive, 0.1 becomes 0.10009765625.
  EXPECT_EQ(rounded.tensors.at("a").values[1], -2.5f);
  EXPECT_EQ(rounded.tensors.at("a").values[3], 0.10009765625f);
  EXPECT_EQ(rounded.tensors.at("b").values[0], 42.0f);
}

TEST(Safetensors, Bf16ConversionRoundsToNearestEven) {
  EXPECT_EQ(float_to_bf16(1.0f), 0x3f80);
  EXPECT_EQ(bf16_to_float(0x3f80), 1.0f);
  // 1 + 2^-8 lies exactly between two bfloat16 values: ties go to the even one (1.0).
  EXPECT_EQ(float_to_bf16(1.0f + 1.0f / 256), 0x3f80);
  // 1 + 3 * 2^-8 is a tie between 1 + 2^-7 (odd) and 1 + 2^-6 (even).
  EXPECT_EQ(float_to_bf16(1.0f + 3.0f / 256), 0x3f82);
  EXPECT_TRUE(std::isnan(bf16_to_float(float_to_bf16(std::nanf("")))));
}

TEST(Safetensors, RejectsAFileShorterThanItsHeaderLength) {
  const auto path = temp_path("short.safetensors");
  write_bytes(path, "abc");
  EXPECT_NE(error_of([&] { read_safetensors(path); }).find("too short"), std::string::npos);
  // A header length bigger than the file: a truncated file or wrong magic.
  write_bytes(path, raw_file("{}", "", 5000));
  const auto message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find(path), std::string::npos) << message;
  EXPECT_NE(message.find("header length 5000 runs past the end"), std::string::npos) << message;
}

TEST(Safetensors, RejectsSomethingThatIsNotSafetensors) {
  const auto path = temp_path("magic.safetensors");
  write_bytes(path, "\x89PNG\r\n\x1a\n plus some more bytes of an image");
  const auto message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("runs past the end"), std::string::npos) << message;
  write_bytes(path, raw_file("[1, 2, 3]", ""));
  EXPECT_NE(error_of([&] { read_safetensors(path); }).find("does not start with '{'"),
            std::string::npos);
}

TEST(Safetensors, RejectsBadJson) {
  const auto path = temp_path("json.safetensors");
  write_bytes(path, raw_file("{\"a\": {\"dtype\": \"F32\", ", ""));
  const auto message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("header is not valid JSON"), std::string::npos) << message;
  write_bytes(path, raw_file(R"({"a": {"dtype": "F32", "shape": [1]}})", "abcd"));
  EXPECT_NE(error_of([&] { read_safetensors(path); }).find("tensor a: header entry has no \"data_offsets\""),
            std::string::npos);
  write_bytes(path, raw_file(R"({"a": {"dtype": "F32", "shape": [-1], "data_offsets": [0, 4]}})", "abcd"));
  EXPECT_NE(error_of([&] { read_safetensors(path); }).find("non-integer or negative"), std::string::npos);
}

TEST(Safetensors, RejectsAnUnsupportedDtype) {
  const auto path = temp_path("dtype.safetensors");
  write_bytes(path, raw_file(R"({"w": {"dtype": "F16", "shape": [2], "data_offsets": [0, 4]}})", "abcd"));
  const auto message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("tensor w has dtype F16"), std::string::npos) << message;
  EXPECT_NE(message.find("F32 or BF16"), std::string::npos) << message;
}

TEST(Safetensors, RejectsOffsetsOutOfBoundsMismatchedOrOverlapping) {
  const auto path = temp_path("offsets.safetensors");
  write_bytes(path, raw_file(R"({"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}})", "abcd"));
  auto message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("tensor w has data_offsets [0, 8] past the end of the data (4 bytes)"),
            std::string::npos) << message;
  write_bytes(path, raw_file(R"({"w": {"dtype": "F32", "shape": [3], "data_offsets": [0, 8]}})", "abcdefgh"));
  message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("shape [3] of F32 (12 bytes) but its data_offsets span 8 bytes"),
            std::string::npos) << message;
  write_bytes(path, raw_file(R"({"v": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
                                 "w": {"dtype": "F32", "shape": [1], "data_offsets": [4, 8]}})",
                             "abcdefgh"));
  message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("tensors v and w overlap"), std::string::npos) << message;
  write_bytes(path, raw_file(R"({"w": {"dtype": "F32", "shape": [1], "data_offsets": [8, 4]}})", "abcdefgh"));
  EXPECT_NE(error_of([&] { read_safetensors(path); }).find("end before they begin"), std::string::npos);
}

TEST(TransformerLoader, LoadsWhatItSavedInF32AndBf16) {
  const auto weights = random_transformer(small_config(), 7);
  const auto path = temp_path("model.safetensors");
  save_transformer(path, weights);
  const auto loaded = load_transformer(path);
  EXPECT_EQ(loaded.config.d_model, 8);
  EXPECT_EQ(loaded.config.n_layers, 2);
  EXPECT_EQ(loaded.tensors.size(), expected_tensors(small_config()).size());
  for (const auto& [name, tensor] : weights.tensors)
    EXPECT_EQ(loaded.tensor(name).values, tensor.values) << name;

  save_transformer(path, weights, TensorDtype::bf16);
  const auto rounded = load_transformer(path);
  const auto& original = weights.tensor("blocks.1.attn.qkv.weight").values;
  const auto& stored = rounded.tensor("blocks.1.attn.qkv.weight").values;
  for (std::size_t i = 0; i < original.size(); ++i)
    EXPECT_NEAR(stored[i], original[i], std::abs(original[i]) / 256) << i;
}

TEST(TransformerLoader, TruncatedModelFile) {
  const auto path = temp_path("truncated.safetensors");
  save_transformer(path, random_transformer(small_config(), 1));
  const auto bytes = read_bytes(path);
  write_bytes(path, bytes.substr(0, bytes.size() - 10));
  auto message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find("the file is truncated"), std::string::npos) << message;
  write_bytes(path, bytes.substr(0, 100));  // cut inside the header
  message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find("runs past the end of the file (100 bytes)"), std::string::npos) << message;
}

TEST(TransformerLoader, MissingTensor) {
  auto weights = random_transformer(small_config(), 2);
  weights.tensors.erase("blocks.1.ffn.fc2.bias");
  const auto path = temp_path("missing.safetensors");
  write_safetensors(path, weights.tensors,
                    {{"format", "riskstar-transformer"}, {"version", "1"},
                     {"config", transformer_config_json(weights.config)}});
  const auto message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find(path + ": tensor blocks.1.ffn.fc2.bias is missing (shape [8] expected"),
            std::string::npos) << message;
}

TEST(TransformerLoader, ExtraTensor) {
  auto weights = random_transformer(small_config(), 3);
  weights.tensors["blocks.2.ln1.weight"] = {{8}, std::vector<float>(8, 1.0f), TensorDtype::f32};
  const auto path = temp_path("extra.safetensors");
  write_safetensors(path, weights.tensors,
                    {{"format", "riskstar-transformer"}, {"version", "1"},
                     {"config", transformer_config_json(weights.config)}});
  const auto message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find("unexpected tensor blocks.2.ln1.weight (shape [8])"), std::string::npos)
      << message;
  EXPECT_NE(message.find("2 blocks"), std::string::npos) << message;
}

TEST(TransformerLoader, WrongShape) {
  auto weights = random_transformer(small_config(), 4);
  weights.tensors["blocks.1.attn.qkv.weight"] = {{24, 7}, std::vector<float>(24 * 7), TensorDtype::f32};
  const auto path = temp_path("shape.safetensors");
  write_safetensors(path, weights.tensors,
                    {{"format", "riskstar-transformer"}, {"version", "1"},
                     {"config", transformer_config_json(weights.config)}});
  const auto message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find(path + ": tensor blocks.1.attn.qkv.weight has shape [24, 7], expected "
                                "[24, 8] for input_kind cell, 4 x 5 maps, d_model 8, d_ff 12: the "
                                "file does not match its config"),
            std::string::npos) << message;
}

TEST(TransformerLoader, WrongDtype) {
  // A valid model whose head.bias is stored as F64: rewrite that one header entry.
  const auto path = temp_path("dtype-model.safetensors");
  save_transformer(path, random_transformer(small_config(), 5));
  auto bytes = read_bytes(path);
  const auto entry = bytes.find("\"head.bias\":{\"data_offsets\"");
  ASSERT_NE(entry, std::string::npos);
  const auto dtype = bytes.find("\"dtype\":\"F32\"", entry);
  ASSERT_NE(dtype, std::string::npos);
  bytes.replace(dtype, 13, "\"dtype\":\"F64\"");
  write_bytes(path, bytes);
  const auto message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find("tensor head.bias has dtype F64; riskstar reads F32 or BF16"),
            std::string::npos) << message;
}

TEST(TransformerLoader, MetadataMustNameTheFormatAndAValidConfig) {
  const auto weights = random_transformer(small_config(), 6);
  const auto path = temp_path("metadata.safetensors");
  write_safetensors(path, weights.tensors, {});
  EXPECT_NE(error_of([&] { load_transformer(path); }).find("__metadata__ has no \"format\""),
            std::string::npos);
  write_safetensors(path, weights.tensors,
                    {{"format", "riskstar-transformer"}, {"version", "2"}, {"config", "{}"}});
  EXPECT_NE(error_of([&] { load_transformer(path); }).find("format version \"2\" is not supported"),
            std::string::npos);
}

TEST(TransformerLoader, CorruptedBytesGiveAnInputErrorOrAValidModelNeverACrash) {
  const auto path = temp_path("corrupt.safetensors");
  save_transformer(path, random_transformer(small_config(), 8));
  const auto bytes = read_bytes(path);
  std::mt19937 generator(99);
  std::uniform_int_distribution<std::size_t> position(0, bytes.size() - 1);
  std::uniform_int_distribution<int> value(0, 255);
  int rejected = 0;
  for (int trial = 0; trial < 300; ++trial) {
    auto corrupted = bytes;
    // Mostly the header (where a flipped byte changes meaning), sometimes a truncation.
    const std::size_t at = trial % 3 == 0 ? position(generator) : position(generator) % 1200;
    if (trial % 10 == 9) {
      corrupted.resize(at);
    } else {
      corrupted[at] = char(value(generator));
    }
    write_bytes(path, corrupted);
    try {
      load_transformer(path);
    } catch (const InputError&) {
      ++rejected;
    }
  }
  EXPECT_GT(rejected, 50);  // most header bytes matter
}

TEST(TransformerLoader, ConfigErrorsNameTheKey) {
  const auto json = transformer_config_json(small_config());
  const auto with = [&](const std::string& from, const std::string& to) {
    auto text = json;
    const auto at = text.find(from);
    EXPECT_NE(at, std::string::npos) << from << " not in " << text;
    return text.replace(at, from.size(), to);
  };
  EXPECT_EQ(parse_transformer_config(json, "m").d_ff, 12);
  EXPECT_NE(error_of([&] { parse_transformer_config(with("\"d_model\":8", "\"d_model\":9"), "m"); })
                .find("d_model 9 is not divisible by n_heads 2"),
            std::string::npos);
  EXPECT_NE(error_of([&] { parse_transformer_config(with("\"d_ff\":12,", ""), "m"); })
                .find("m: config has no \"d_ff\""),
            std::string::npos);
  EXPECT_NE(error_of([&] { parse_transformer_config(with("\"cell\"", "\"pixel\""), "m"); })
                .find("input_kind \"pixel\" is not \"full\" or \"cell\""),
            std::string::npos);
  EXPECT_NE(error_of([&] { parse_transformer_config(with("\"d_model\":8", "\"d_model\":\"8\""), "m"); })
                .find("config \"d_model\" is \"8\", expected an integer"),
            std::string::npos);
  EXPECT_NE(error_of([&] { parse_transformer_config("{\"rows\": ", "m"); }).find("not valid JSON"),
            std::string::npos);
  // Provenance keys are ignored.
  EXPECT_EQ(parse_transformer_config(with("{", "{\"target\":\"oracle\",\"steps\":5,"), "m").rows, 4);
  // table_offset is optional (0 when absent), round-trips, and must be a number in [-8, 8].
  EXPECT_EQ(parse_transformer_config(json, "m").table_offset, 0.0f);
  EXPECT_EQ(json.find("table_offset"), std::string::npos);
  auto offset_config = small_config();
  offset_config.table_offset = 0.25f;
  EXPECT_EQ(parse_transformer_config(transformer_config_json(offset_config), "m").table_offset, 0.25f);
  EXPECT_NE(error_of([&] { parse_transformer_config(with("{", "{\"table_offset\":9,"), "m"); })
                .find("table_offset 9.000000 must be a number in [-8, 8]"),
            std::string::npos);
  // table_floor is optional ("none" when absent, and then not written), round-trips, and is checked.
  EXPECT_EQ(parse_transformer_config(json, "m").table_floor, TableFloor::none);
  EXPECT_EQ(json.find("table_floor"), std::string::npos);
  auto floor_config = offset_config;
  floor_config.table_floor = TableFloor::bfs;
  EXPECT_EQ(parse_transformer_config(transformer_config_json(floor_config), "m").table_floor, TableFloor::bfs);
  EXPECT_NE(error_of([&] { parse_transformer_config(with("{", "{\"table_floor\":\"max\","), "m"); })
                .find("m: config table_floor \"max\" is not \"none\" or \"bfs\""),
            std::string::npos);
  EXPECT_NE(error_of([&] { parse_transformer_config(with("{", "{\"table_offset\":\"x\","), "m"); })
                .find("config \"table_offset\" is \"x\", expected a number"),
            std::string::npos);
}

}  // namespace
}  // namespace riskstar
