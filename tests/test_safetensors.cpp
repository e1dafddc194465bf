// The safetensors reader and the transformer loader: good files round-trip, and every kind of bad
// file (truncated, wrong header, bad JSON, missing/extra tensor, wrong shape or dtype) is rejected
// with a message that names the file, the tensor and what is wrong.
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <random>
#include <string>

#include <gtest/gtest.h>

#include "test_support.h"

#include "engine/errors.h"
#include "kernels/safetensors.h"
#include "kernels/strict_json.h"
#include "kernels/transformer_config.h"

namespace riskstar {
namespace {

using test_support::error_of;

std::string temp_path(const std::string& name) {
  // The pid keeps two test runs on one machine off each other's files.
  return (std::filesystem::path(testing::TempDir()) /
          ("riskstar-st-" + std::to_string(::getpid()) + "-" + name)).string();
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
  // One that fits the file but not the format's limit says so (it said "runs past the end").
  write_bytes(path, raw_file("{}", std::string((100 << 20) + 1, ' '), (100 << 20) + 1));
  EXPECT_NE(error_of([&] { read_safetensors(path); })
                .find(path + ": header length 104857601 is more than the 104857600 bytes a safetensors "
                             "header may have"),
            std::string::npos);
  std::filesystem::remove(path);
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

// nlohmann quotes the token it stopped in: a 5 MB unterminated string made a 5 MB message.
TEST(Safetensors, AHugeBadTokenGivesAShortMessage) {
  const auto path = temp_path("long-token.safetensors");
  write_bytes(path, raw_file("{\"" + std::string(5000000, 'n'), ""));
  const auto message = error_of([&] { read_safetensors(path); });
  EXPECT_LT(message.size(), 2100u);
  EXPECT_TRUE(message.starts_with(path + ": header is not valid JSON")) << message.substr(0, 200);
  EXPECT_TRUE(message.ends_with("the file is corrupted or not a safetensors file; copy the file again or "
                                "re-export the model")) << message;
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

// The reference format's rule: tensors cover the data section exactly, back to back from byte 0.
TEST(Safetensors, RejectsTrailingBytesAndGapsInTheDataSection) {
  const auto path = temp_path("coverage.safetensors");
  const std::string one = R"({"w": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}})";
  write_bytes(path, raw_file(one, "abcdXY"));
  auto message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find(path + ": the data section (file byte " + std::to_string(8 + one.size()) +
                         " on) is 6 bytes long but the tensors end at data byte 4 (the end of w), "
                         "leaving 2 bytes that belong to no tensor"),
            std::string::npos) << message;
  EXPECT_NE(message.find("re-export the model"), std::string::npos) << message;
  write_bytes(path, raw_file(R"({"v": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]},
                                 "w": {"dtype": "F32", "shape": [1], "data_offsets": [8, 12]}})",
                             "abcdefghijkl"));
  message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("data bytes [4, 8), between tensors v and w, belong to no tensor"), std::string::npos)
      << message;
  write_bytes(path, raw_file(R"({"w": {"dtype": "F32", "shape": [1], "data_offsets": [4, 8]}})", "abcdefgh"));
  message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("data bytes [0, 4), before the first tensor, w, belong to no tensor"), std::string::npos)
      << message;
  write_bytes(path, raw_file("{}", "abcd"));  // no tensors, yet data
  message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find("tensors end at data byte 0, leaving 4 bytes"), std::string::npos) << message;
  // Empty tensors take no bytes and may sit anywhere a tensor boundary is.
  write_bytes(path, raw_file(R"({"e": {"dtype": "F32", "shape": [0], "data_offsets": [4, 4]},
                                 "v": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]},
                                 "w": {"dtype": "BF16", "shape": [2], "data_offsets": [4, 8]}})",
                             std::string(8, '\0')));
  EXPECT_EQ(read_safetensors(path).tensors.size(), 3u);
}

// A header value nested 100,000 lists deep parsed, and dump() in the message about it then recursed
// until the stack overflowed: a crash, not a message. The model config string likewise.
TEST(Safetensors, DeeplyNestedJsonIsRefusedNotACrash) {
  const std::string deep = std::string(100000, '[') + std::string(100000, ']');
  const auto path = temp_path("deep.safetensors");
  write_bytes(path, raw_file("{\"x\":{\"dtype\":\"F32\",\"shape\":" + deep + ",\"data_offsets\":[0,4]}}",
                             std::string(4, '\0')));
  auto message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find(path + ": header nests lists or objects more than 64 levels deep: the file is "
                                "corrupted or not a safetensors file"),
            std::string::npos) << message.substr(0, 300);
  message = error_of([&] { parse_transformer_config("{\"rows\":" + deep + "}", "m"); });
  EXPECT_NE(message.find("m: __metadata__ config nests lists or objects more than 64 levels deep"),
            std::string::npos) << message.substr(0, 300);
  // 64 levels are fine (a header needs 3, a config 1).
  EXPECT_NO_THROW(parse_strict_json(std::string(64, '[') + std::string(64, ']'), "j", ""));
  EXPECT_NE(error_of([&] { parse_strict_json(std::string(65, '[') + std::string(65, ']'), "j", ""); })
                .find("j nests lists or objects more than 64 levels deep"),
            std::string::npos);
}

// A key given twice in one object was read as the last of the two without a word (the safetensors
// library refuses such a file): a tensor listed twice, with another shape the first time; a
// "dtype" given twice in one entry; a metadata or config key twice.
TEST(Safetensors, KeysGivenTwiceAreRefused) {
  const auto path = temp_path("twice.safetensors");
  const std::string entry = "{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,8]}";
  write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":[1,2],\"data_offsets\":[0,8]},\"a\":" +
                                 entry + "}", std::string(8, '\0')));
  auto message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find(path + ": header names \"a\" twice in the top-level object (JSON readers "
                                "differ on which one counts): the file is corrupted"),
            std::string::npos) << message;
  write_bytes(path, raw_file("{\"a\":{\"dtype\":\"BF16\",\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,8]}}",
                             std::string(8, '\0')));
  message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find(path + ": header names \"dtype\" twice in the object at \"a\""), std::string::npos)
      << message;
  write_bytes(path, raw_file("{\"__metadata__\":{\"version\":\"2\",\"version\":\"1\"},\"a\":" + entry + "}",
                             std::string(8, '\0')));
  message = error_of([&] { read_safetensors(path); });
  EXPECT_NE(message.find(path + ": header names \"version\" twice in the object at \"__metadata__\""),
            std::string::npos) << message;
  // The same entry twice is refused too: it is not what a writer makes.
  write_bytes(path, raw_file("{\"a\":" + entry + ",\"a\":" + entry + "}", std::string(8, '\0')));
  EXPECT_NE(error_of([&] { read_safetensors(path); }).find("names \"a\" twice"), std::string::npos);
  // In the config: the later table_offset counted.
  auto config = transformer_config_json(small_config());
  config.insert(1, "\"table_offset\":5,\"table_offset\":0.5,");
  message = error_of([&] { parse_transformer_config(config, "m"); });
  EXPECT_NE(message.find("m: __metadata__ config names \"table_offset\" twice in the top-level object"),
            std::string::npos) << message;
  EXPECT_NO_THROW(parse_strict_json("{\"a\":{\"k\":1},\"b\":{\"k\":1},\"c\":[{\"k\":1},{\"k\":2}]}", "j", ""));
}

// The first strict parse used nlohmann's parser callback, whose DOM builder rescans the enclosing
// object after each member object: a header of a million tensors took minutes, of 100,000 tensors
// half a minute. Now the checks sit in a SAX handler in front of nlohmann's plain DOM builder.
TEST(Safetensors, StrictParsingTakesTimeInProportionToTheHeader) {
  std::string json = "{";
  for (int i = 0; i < 100000; ++i) json += (i ? ",\"t" : "\"t") + std::to_string(i) + "\":{\"shape\":[1]}";
  json += "}";
  const auto start = std::chrono::steady_clock::now();
  EXPECT_EQ(parse_strict_json(json, "j", "").size(), 100000u);
  const std::chrono::duration<double> took = std::chrono::steady_clock::now() - start;
  EXPECT_LT(took.count(), 5.0);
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

// The fuzzed case: a header length one short still parses (the JSON ends in padding spaces) and
// used to load every tensor shifted by a byte; trailing bytes used to be ignored.
TEST(TransformerLoader, HeaderLengthOneShortOrTrailingBytes) {
  const auto path = temp_path("shifted.safetensors");
  save_transformer(path, random_transformer(small_config(), 1));
  const auto bytes = read_bytes(path);
  std::uint64_t header_length = 0;
  std::memcpy(&header_length, bytes.data(), 8);
  // Eight more padding spaces keep the data aligned and make the header end in one for certain.
  const std::string header = bytes.substr(8, header_length) + std::string(8, ' ');
  const std::string data = bytes.substr(8 + header_length);
  write_bytes(path, raw_file(header, data));
  ASSERT_NO_THROW(load_transformer(path));
  write_bytes(path, raw_file(header, data, header.size() - 1));
  auto message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find(path + ": the data section (file byte " + std::to_string(8 + header.size() - 1) +
                         " on) is " + std::to_string(data.size() + 1) + " bytes long but the tensors end at data byte " +
                         std::to_string(data.size())),
            std::string::npos) << message;
  EXPECT_NE(message.find("the header length " + std::to_string(header.size() - 1) + " is 1 too small"),
            std::string::npos) << message;
  write_bytes(path, raw_file(header, data + std::string(16, '\0')));
  message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find("leaving 16 bytes that belong to no tensor"), std::string::npos) << message;
}

// What the exporter writes (tools/train/riskstar_train/export.py: back to back, header padded with
// spaces) must keep loading: every shipped model and every golden fixture.
TEST(TransformerLoader, EveryShippedAndGoldenModelLoads) {
  int loaded = 0;
  for (const std::string& folder : {std::string(RISKSTAR_SOURCE_DIR) + "/weights",
                                    std::string(RISKSTAR_TEST_DATA) + "/golden"}) {
    for (const auto& entry : std::filesystem::directory_iterator(folder)) {
      if (entry.path().extension() != ".safetensors") continue;
      EXPECT_NO_THROW(load_transformer(entry.path().string())) << entry.path();
      ++loaded;
    }
  }
  EXPECT_GE(loaded, 12);  // 6 shipped, 6 golden when this was written
}

// A NaN or infinite weight makes every table NaN (and NaN to int is undefined): refused at load,
// naming the tensor, the element and its row and column.
TEST(TransformerLoader, NonFiniteWeightsNameTheTensorAndTheElement) {
  const auto path = temp_path("nonfinite.safetensors");
  const auto write_with = [&](const std::string& name, std::size_t at, float value, TensorDtype dtype) {
    auto weights = random_transformer(small_config(), 10);
    auto& values = weights.tensors.at(name).values;
    if (at < values.size()) values[at] = value;
    else std::fill(values.begin(), values.end(), value);  // past the end: every value
    write_safetensors(path, weights.tensors,
                      {{"format", "riskstar-transformer"}, {"version", "1"},
                       {"config", transformer_config_json(weights.config)}},
                      dtype);
  };
  write_with("blocks.0.ffn.fc1.weight", 0, std::nanf(""), TensorDtype::f32);
  auto message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find(path + ": tensor blocks.0.ffn.fc1.weight [12, 8] holds NaN at element 0 (row 0, "
                                "column 0); 1 of its 96 values is not finite"),
            std::string::npos) << message;
  EXPECT_NE(message.find("re-export the model from a checkpoint with finite weights"), std::string::npos) << message;
  write_with("head.bias", std::size_t(-1), std::numeric_limits<float>::infinity(), TensorDtype::f32);
  message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find("tensor head.bias [20] holds inf at element 0; 20 of its 20 values are not finite"),
            std::string::npos) << message;
  // Anywhere in a tensor, in BF16 too (widened exactly, NaN stays NaN).
  write_with("blocks.1.attn.qkv.weight", 8 * 17 + 5, -std::numeric_limits<float>::infinity(), TensorDtype::bf16);
  message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find("tensor blocks.1.attn.qkv.weight [24, 8] holds -inf at element 141 (row 17, column 5)"),
            std::string::npos) << message;
  // Nothing writes such a file either.
  auto weights = random_transformer(small_config(), 11);
  weights.tensors.at("input.bias").values[7] = std::nanf("");
  EXPECT_NE(error_of([&] { save_transformer(path, weights); })
                .find("transformer weights: tensor input.bias [8] holds NaN at element 7; 1 of its 8 values"),
            std::string::npos);
  // Deep in a large tensor (the scan goes by blocks of thousands): a full-input W_in of 8 x 8 maps.
  auto full = small_config();
  full.rows = 8;
  full.cols = 8;
  full.input_kind = InputKind::full;
  auto big = random_transformer(full, 12);
  big.tensors.at("input.weight").values[20000] = std::nanf("");  // (T*C, T) = (512, 64)
  EXPECT_NE(error_of([&] { save_transformer(path, big); })
                .find("tensor input.weight [512, 64] holds NaN at element 20000 (row 312, column 32)"),
            std::string::npos);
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

// A config n_layers of 2^24 in a file of 2 blocks: the loader listed the 201M tensors the config
// asks for before it looked for the first (minutes and tens of gigabytes for a 10 kB file).
TEST(TransformerLoader, AHugeLayerCountStopsAtTheFirstMissingBlock) {
  const auto weights = random_transformer(small_config(), 21);
  auto config = small_config();
  config.n_layers = 1 << 24;
  const auto path = temp_path("layers.safetensors");
  write_safetensors(path, weights.tensors,
                    {{"format", "riskstar-transformer"}, {"version", "1"},
                     {"config", transformer_config_json(config)}});
  const auto start = std::chrono::steady_clock::now();
  const auto message = error_of([&] { load_transformer(path); });
  const std::chrono::duration<double> took = std::chrono::steady_clock::now() - start;
  EXPECT_NE(message.find(path + ": tensor blocks.2.ln1.weight is missing"), std::string::npos) << message;
  EXPECT_LT(took.count(), 5.0);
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
                .find("m: config \"table_offset\" is 9, expected a number in [-8, 8]"),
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

// Sizes whose product passes 2^63 wrapped around in the size check (signed overflow) and passed it:
// 4096 x 4096 maps of full input with d_model 65536 (a product of 2^64), and 2^24 x 2^24 maps.
TEST(TransformerLoader, ConfigSizesTooLargeForAnyIntegerAreRefused) {
  auto config = small_config();
  config.rows = config.cols = 4096;
  config.input_kind = InputKind::full;
  config.d_model = 65536;
  config.n_heads = 1;
  config.d_ff = 1;
  EXPECT_NE(error_of([&] { validate_transformer_config(config, "m"); })
                .find("m: config is too large (4096 x 4096 maps, d_model 65536, d_ff 1)"),
            std::string::npos);
  config.rows = config.cols = config.d_model = 1 << 24;
  config.input_kind = InputKind::cell;
  EXPECT_NE(error_of([&] { parse_transformer_config(transformer_config_json(config), "m"); })
                .find("m: config is too large"),
            std::string::npos);
}

// The numbers of the config that mean something only in a range (docs/model-format.md): each
// message names the key, the value and the range.
TEST(TransformerLoader, ConfigNumbersOutsideTheirRangeNameKeyValueAndRange) {
  const auto json = transformer_config_json(small_config());
  const auto with = [&](const std::string& key, const std::string& value) {
    auto text = json;
    const auto at = text.find("\"" + key + "\":");
    EXPECT_NE(at, std::string::npos) << key << " not in " << text;
    const auto end = text.find_first_of(",}", at);
    return text.replace(at, end - at, "\"" + key + "\":" + value);
  };
  struct Bad {
    const char* key;
    const char* value;
    const char* expected;
  };
  const Bad bad[] = {
      {"unreachable_cap", "-5", "config \"unreachable_cap\" is -5, expected a finite number >= 2"},
      {"unreachable_cap", "1.5", "config \"unreachable_cap\" is 1.5, expected a finite number >= 2"},
      {"unreachable_cap", "1e39", "config \"unreachable_cap\" is 1e+39, outside float32's range"},
      {"output_scale", "0", "config \"output_scale\" is 0, expected a finite number > 0"},
      {"output_scale", "-2.5", "config \"output_scale\" is -2.5, expected a finite number > 0"},
      {"output_offset", "1e308", "config \"output_offset\" is 1e+308, outside float32's range"},
      {"layer_norm_eps", "0", "config \"layer_norm_eps\" is 0, expected a finite number > 0"},
      {"layer_norm_eps", "-1e-30", "config \"layer_norm_eps\" is -1e-30, expected a finite number > 0"},
  };
  for (const auto& [key, value, expected] : bad) {
    const auto message = error_of([&] { parse_transformer_config(with(key, value), "m"); });
    EXPECT_NE(message.find(std::string("m: ") + expected), std::string::npos) << message;
  }
  // The edges of the ranges are fine.
  EXPECT_EQ(parse_transformer_config(with("unreachable_cap", "2"), "m").unreachable_cap, 2.0f);
  EXPECT_EQ(parse_transformer_config(with("output_offset", "-1000"), "m").output_offset, -1000.0f);
  EXPECT_EQ(parse_transformer_config(with("output_scale", "1e-3"), "m").output_scale, 1e-3f);
  // In a weights file: the message names the file (the fuzzed case, an unreachable_cap of -5).
  const auto weights = random_transformer(small_config(), 13);
  const auto path = temp_path("cap.safetensors");
  write_safetensors(path, weights.tensors,
                    {{"format", "riskstar-transformer"}, {"version", "1"},
                     {"config", with("unreachable_cap", "-5")}});
  const auto message = error_of([&] { load_transformer(path); });
  EXPECT_NE(message.find(path + ": config \"unreachable_cap\" is -5, expected a finite number >= 2"),
            std::string::npos) << message;
}

// The project's standard for bad input: each message names the file and says what to do. Many of the
// loader's named what was wrong and stopped there ("header entry has no \"dtype\"", "config
// \"n_heads\" is 0, expected a positive size", "the file is truncated"); each now ends in the fix
// (copy the file again, re-export the model, export it with tools/train/export.py).
TEST(TransformerLoader, EveryRefusalNamesTheFileAndWhatToDo) {
  const auto model = random_transformer(small_config(), 31);
  const auto config = transformer_config_json(model.config);
  const std::map<std::string, std::string> metadata = {
      {"format", "riskstar-transformer"}, {"version", "1"}, {"config", config}};
  const auto path = temp_path("refusal.safetensors");
  save_transformer(path, model);
  const std::string good = read_bytes(path);
  const std::string entry = "{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}";
  const std::string four(4, '\0');
  // Each case writes the file at `path` its own way.
  const std::vector<std::pair<const char*, std::function<void()>>> cases = {
      {"truncated to 5 bytes", [&] { write_bytes(path, good.substr(0, 5)); }},
      {"truncated in the header", [&] { write_bytes(path, good.substr(0, 100)); }},
      {"truncated in the data", [&] { write_bytes(path, good.substr(0, good.size() - 3)); }},
      {"trailing bytes", [&] { write_bytes(path, good + "xyz"); }},
      {"no '{'", [&] { write_bytes(path, raw_file("[1]", "")); }},
      {"bad JSON", [&] { write_bytes(path, raw_file("{\"a\":", "")); }},
      {"entry not an object", [&] { write_bytes(path, raw_file("{\"a\":1}", "")); }},
      {"entry without dtype", [&] { write_bytes(path, raw_file("{\"a\":{\"shape\":[1],\"data_offsets\":[0,4]}}", four)); }},
      {"dtype not a string", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":1,\"shape\":[1],\"data_offsets\":[0,4]}}", four)); }},
      {"dtype I32", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"I32\",\"shape\":[1],\"data_offsets\":[0,4]}}", four)); }},
      {"shape not a list", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":1,\"data_offsets\":[0,4]}}", four)); }},
      {"negative extent", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":[-1],\"data_offsets\":[0,4]}}", four)); }},
      {"offsets not a pair", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0]}}", four)); }},
      {"offsets reversed", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[4,0]}}", four)); }},
      {"offsets past the end", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[4,8]}}", four)); }},
      {"size mismatch", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,4]}}", four)); }},
      {"shape too large", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":[4294967296,4294967296],\"data_offsets\":[0,4]}}", four)); }},
      {"overlap", [&] { write_bytes(path, raw_file("{\"a\":" + entry + ",\"b\":" + entry + "}", four)); }},
      {"gap", [&] { write_bytes(path, raw_file("{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[4,8]}}", four + four)); }},
      {"key twice", [&] { write_bytes(path, raw_file("{\"a\":" + entry + ",\"a\":" + entry + "}", four)); }},
      {"nested 65 deep", [&] { write_bytes(path, raw_file("{\"a\":" + std::string(65, '[') + std::string(65, ']') + "}", "")); }},
      {"__metadata__ not an object", [&] { write_bytes(path, raw_file("{\"__metadata__\":1,\"a\":" + entry + "}", four)); }},
      {"metadata value not a string", [&] { write_bytes(path, raw_file("{\"__metadata__\":{\"version\":1},\"a\":" + entry + "}", four)); }},
      {"no format", [&] { write_safetensors(path, model.tensors, {}); }},
      {"another format", [&] { write_safetensors(path, model.tensors, {{"format", "other"}, {"version", "1"}, {"config", config}}); }},
      {"another version", [&] { write_safetensors(path, model.tensors, {{"format", "riskstar-transformer"}, {"version", "9"}, {"config", config}}); }},
  };
  const auto with_config = [&](const std::string& text) {
    return [&, text] {
      write_safetensors(path, model.tensors, {{"format", "riskstar-transformer"}, {"version", "1"}, {"config", text}});
    };
  };
  const auto replaced = [&](const std::string& from, const std::string& to) {
    std::string text = config;
    const auto at = text.find(from);
    EXPECT_NE(at, std::string::npos) << from;
    return text.replace(at, from.size(), to);
  };
  const std::vector<std::pair<const char*, std::function<void()>>> config_cases = {
      {"config not JSON", with_config("{")},
      {"config not an object", with_config("[1]")},
      {"config without d_ff", with_config(replaced("\"d_ff\":12,", ""))},
      {"d_ff a string", with_config(replaced("\"d_ff\":12", "\"d_ff\":\"12\""))},
      {"n_heads 0", with_config(replaced("\"n_heads\":2", "\"n_heads\":0"))},
      {"n_layers -1", with_config(replaced("\"n_layers\":2", "\"n_layers\":-1"))},
      {"d_model not divisible", with_config(replaced("\"n_heads\":2", "\"n_heads\":3"))},
      {"unknown input_kind", with_config(replaced("\"cell\"", "\"pixel\""))},
      {"unknown norm", with_config(replaced("\"pre\"", "\"mid\""))},
      {"layer_norm_eps not a number", with_config(replaced("\"layer_norm_eps\":", "\"layer_norm_eps\":\"x\",\"_\":"))},
      {"too large", with_config(replaced("\"d_model\":8", "\"d_model\":16777216"))},
      {"unreachable_cap 1", with_config(replaced("\"unreachable_cap\":64.0", "\"unreachable_cap\":1"))},
      {"too few layers in the file", with_config(replaced("\"n_layers\":2", "\"n_layers\":3"))},
      {"too many layers in the file", with_config(replaced("\"n_layers\":2", "\"n_layers\":1"))},
      {"another d_ff", with_config(replaced("\"d_ff\":12", "\"d_ff\":14"))},
  };
  int checked = 0;
  for (const auto& list : {cases, config_cases}) {
    for (const auto& [name, write] : list) {
      write();
      const auto message = error_of([&] { load_transformer(path); });
      EXPECT_TRUE(message.starts_with(path + ": ")) << name << ": " << message;
      EXPECT_NE(message.find("export"), std::string::npos) << name << ": " << message;
      ++checked;
    }
  }
  EXPECT_EQ(checked, 41);
  // NaN weights (their message names the fix already) and a good file, for contrast.
  auto nan_model = model;
  nan_model.tensors.at("head.bias").values[1] = NAN;
  write_safetensors(path, nan_model.tensors, metadata);
  EXPECT_NE(error_of([&] { load_transformer(path); }).find("re-export the model"), std::string::npos);
  write_bytes(path, good);
  EXPECT_NO_THROW(load_transformer(path));
}

}  // namespace
}  // namespace riskstar
