// Map loading and validation: .npy variants (dtype, rank, order), text grids, and every bad input.
#include <gtest/gtest.h>
#include <sys/stat.h>

#include "test_support.h"

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <stdexcept>
#include <thread>
#include <utility>
#include <vector>

#include "engine/errors.h"
#include "engine/npy.h"
#include "engine/risk_map.h"

namespace riskstar {
namespace {

using test_support::error_of;

std::filesystem::path temp_dir() {
  auto dir = std::filesystem::temp_directory_path() / ("riskstar_maps_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  return dir;
}

// Writes a .npy with the header dict `dict` as given (padded as numpy pads it) and `payload`, in
// format `version`.`minor` (a 2-byte header length for version 1, else 4), so tests control every
// header byte.
std::string write_npy_with_header(const std::string& name, std::string dict, const std::string& payload,
                                  int version = 1, int minor = 0) {
  const auto path = (temp_dir() / name).string();
  const std::size_t prefix = version == 1 ? 10 : 12;
  dict.append((64 - (prefix + dict.size() + 1) % 64) % 64, ' ');
  dict.push_back('\n');
  std::string bytes = std::string("\x93NUMPY", 6);
  bytes.push_back(static_cast<char>(version));
  bytes.push_back(static_cast<char>(minor));
  for (std::size_t i = 0; i < prefix - 8; ++i) {  // the header length, little-endian
    bytes.push_back(static_cast<char>((dict.size() >> (8 * i)) & 0xff));
  }
  bytes += dict + payload;
  std::ofstream(path, std::ios::binary) << bytes;
  return path;
}

template <typename T>
std::string bytes_of(const std::vector<T>& values) {
  return std::string(reinterpret_cast<const char*>(values.data()), values.size() * sizeof(T));
}

// Writes a .npy by hand so tests control dtype, order and truncation independently of write_npy.
template <typename T>
std::string write_raw_npy(const std::string& name, const std::string& descr, const std::string& shape,
                          bool fortran, const std::vector<T>& values, std::size_t drop_bytes = 0) {
  const std::string dict = "{'descr': '" + descr + "', 'fortran_order': " + (fortran ? "True" : "False") +
                           ", 'shape': " + shape + ", }";
  std::string payload = bytes_of(values);
  payload.resize(payload.size() - drop_bytes);
  return write_npy_with_header(name, dict, payload);
}

// The message of the InputError load_maps throws for a C-order .npy that write_raw_npy writes.
template <typename T>
std::string load_error(const std::string& name, const std::string& descr, const std::string& shape,
                       const std::vector<T>& values, std::size_t drop_bytes = 0) {
  return error_of([&] { load_maps(write_raw_npy(name, descr, shape, false, values, drop_bytes)); });
}

std::string write_text(const std::string& name, const std::string& text) {
  const auto path = (temp_dir() / name).string();
  std::ofstream(path) << text;
  return path;
}

TEST(Maps, LoadsFloat64StackInCOrder) {
  std::vector<double> values(2 * 2 * 3);
  for (std::size_t i = 0; i < values.size(); ++i) values[i] = static_cast<double>(i) / 20.0;
  const auto path = write_raw_npy("stack.npy", "<f8", "(2, 2, 3)", false, values);
  const auto maps = load_maps(path);
  ASSERT_EQ(maps.size(), 2u);
  EXPECT_EQ(maps[1].rows, 2);
  EXPECT_EQ(maps[1].cols, 3);
  // map 1, x = 1, y = 2 is the last value.
  EXPECT_DOUBLE_EQ(maps[1].risk[maps[1].index(1, 2)], 11.0 / 20.0);
  EXPECT_DOUBLE_EQ(load_map(path, 1).risk[0], 6.0 / 20.0);
}

TEST(Maps, LoadsFloat32FortranOrderAsTheSameMap) {
  // The (2, 3) map [[0, .1, .2], [.3, .4, .5]] stored column-major.
  const std::vector<float> fortran = {0.0f, 0.3f, 0.1f, 0.4f, 0.2f, 0.5f};
  const auto path = write_raw_npy("fortran.npy", "<f4", "(2, 3)", true, fortran);
  const RiskMap map = load_map(path);
  ASSERT_EQ(map.rows, 2);
  ASSERT_EQ(map.cols, 3);
  EXPECT_NEAR(map.risk[map.index(0, 1)], 0.1, 1e-7);
  EXPECT_NEAR(map.risk[map.index(1, 0)], 0.3, 1e-7);
  EXPECT_NEAR(map.risk[map.index(1, 2)], 0.5, 1e-7);
}

TEST(Maps, FortranStackMatchesCStack) {
  // A (2, 2, 2) stack in C order and the same stack in Fortran order.
  const std::vector<double> c_order = {0, .1, .2, .3, .4, .5, .6, .7};
  std::vector<double> f_order(8);
  for (int k = 0; k < 2; ++k)
    for (int x = 0; x < 2; ++x)
      for (int y = 0; y < 2; ++y) f_order[k + 2 * x + 4 * y] = c_order[4 * k + 2 * x + y];
  const auto a = load_maps(write_raw_npy("c3.npy", "<f8", "(2, 2, 2)", false, c_order));
  const auto b = load_maps(write_raw_npy("f3.npy", "<f8", "(2, 2, 2)", true, f_order));
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t k = 0; k < a.size(); ++k) EXPECT_EQ(a[k].risk, b[k].risk);
}

TEST(Maps, LoadsTextAndCsvGrids) {
  const RiskMap spaces = load_map(write_text("grid.txt", "# a comment\n0 0.5 1\n0.25 0 0\n"));
  EXPECT_EQ(spaces.rows, 2);
  EXPECT_EQ(spaces.cols, 3);
  EXPECT_DOUBLE_EQ(spaces.risk[spaces.index(0, 1)], 0.5);
  EXPECT_FALSE(spaces.passable(spaces.index(0, 2)));
  const RiskMap commas = load_map(write_text("grid.csv", "0,0.5,1\r\n0.25,0,0\r\n"));
  EXPECT_EQ(commas.risk, spaces.risk);
  // A spreadsheet's export: a UTF-8 byte-order mark before the first value.
  const RiskMap marked = load_map(write_text("bom.csv", "\xef\xbb\xbf" "0,0.5,1\n0.25,0,0\n"));
  EXPECT_EQ(marked.risk, spaces.risk);
}

// A missing value between separators is a missing cell, not a shorter row.
TEST(Maps, RejectsEmptyCsvFieldsWithPosition) {
  const auto middle = error_of([] { load_map(write_text("gap.csv", "0,0,0\n0, ,0\n")); });
  EXPECT_NE(middle.find("gap.csv: line 2, field 2 is empty"), std::string::npos) << middle;
  const auto trailing = error_of([] { load_map(write_text("trail.csv", "0;0;\n")); });
  EXPECT_NE(trailing.find("line 1, field 3 is empty"), std::string::npos) << trailing;
}

TEST(Maps, SaveAndReloadRoundTrip) {
  RiskMap map{3, 2, {0.0, 0.25, 0.5, 1.0, 0.125, 0.75}};
  const auto path = (temp_dir() / "saved.npy").string();
  save_maps(path, {map, map});
  const auto loaded = load_maps(path);
  ASSERT_EQ(loaded.size(), 2u);
  EXPECT_EQ(loaded[1].risk, map.risk);
}

TEST(Maps, RejectsValueOutsideUnitIntervalWithPosition) {
  const auto message = error_of([] { load_map(write_text("high.txt", "0 0\n0 1.7\n")); });
  EXPECT_NE(message.find("high.txt"), std::string::npos) << message;
  EXPECT_NE(message.find("1.7 at (1, 1)"), std::string::npos) << message;
  EXPECT_NE(message.find("outside [0, 1]"), std::string::npos) << message;
  const auto negative = error_of([] { load_map(write_text("low.txt", "0 -0.5\n")); });
  EXPECT_NE(negative.find("-0.5 at (0, 1)"), std::string::npos) << negative;
}

TEST(Maps, RejectsNanAndInfinityWithPosition) {
  const std::vector<double> values = {0.0, std::numeric_limits<double>::quiet_NaN(), 0.0, 0.0};
  const auto message = load_error("nan.npy", "<f8", "(2, 2)", values);
  EXPECT_NE(message.find("NaN at (0, 1)"), std::string::npos) << message;
  const std::vector<double> inf = {0.0, 0.0, std::numeric_limits<double>::infinity(), 0.0};
  const auto stack = load_error("inf.npy", "<f8", "(1, 2, 2)", inf);
  EXPECT_NE(stack.find("not finite"), std::string::npos) << stack;
  EXPECT_NE(stack.find("(1, 0)"), std::string::npos) << stack;
  EXPECT_NE(error_of([] { load_map(write_text("nan.txt", "0 nan\n")); }).find("NaN at (0, 1)"), std::string::npos);
}

TEST(Maps, RejectsMalformedFiles) {
  EXPECT_NE(error_of([] { load_map(write_text("ragged.txt", "0 0 0\n0 0\n")); }).find("line 2 has 2 values"),
            std::string::npos);
  EXPECT_NE(error_of([] { load_map(write_text("word.txt", "0 abc\n")); }).find("'abc' is not a number"),
            std::string::npos);
  EXPECT_NE(error_of([] { load_map(write_text("empty.txt", "# nothing\n")); }).find("no values"),
            std::string::npos);
  EXPECT_NE(error_of([] { load_map(write_text("bad.npy", "not numpy")); }).find("bad magic"), std::string::npos);
  const std::vector<double> four = {0, 0, 0, 0};
  // A file cut short says what to do about it.
  EXPECT_NE(load_error("short.npy", "<f8", "(2, 2)", four, 5)
                .find("truncated data: shape needs 32 bytes, file has 27; the file is cut short: copy it again or "
                      "re-save the array with numpy.save"),
            std::string::npos);
  const std::string cut_header("\x93NUMPY\x01\x00\x40\x00{'descr'", 17);  // a 64-byte header, 7 bytes of it
  const auto header = error_of([&] { load_map(write_text("short-header.npy", cut_header)); });
  EXPECT_NE(header.find("short-header.npy: truncated .npy header (file is 17 bytes); the file is cut short"),
            std::string::npos)
      << header;
  EXPECT_NE(load_error("rank1.npy", "<f8", "(4,)", four).find("expected one map (m, n) or a stack (k, m, n)"),
            std::string::npos);
  EXPECT_NE(load_error("zero.npy", "<f8", "(0, 4)", std::vector<double>{}).find("empty"), std::string::npos);
  const std::vector<std::int16_t> shorts = {0, 0, 0, 0};
  EXPECT_NE(load_error("i2.npy", "<i2", "(2, 2)", shorts).find("unsupported dtype"), std::string::npos);
  EXPECT_NE(error_of([] { load_map("/nonexistent/map.npy"); }).find("cannot open"), std::string::npos);
}

// strtod stops at a NUL byte as at the end of the text: "0.5", NUL, "7" was read as 0.5.
TEST(Maps, ANulByteInsideAValueIsRefused) {
  const auto message = error_of([] { load_map(write_text("nul.txt", std::string("0 0.5\0" "7\n", 8))); });
  EXPECT_NE(message.find("nul.txt: line 1, column 2: '0.5\\x007' is not a number"), std::string::npos) << message;
}

// A risk is a fraction: integer and bool arrays (a mask or a count saved by mistake) are refused
// as maps with the fix, while read_npy still reads them for the files that hold integers (cases).
TEST(Maps, RejectsIntegerAndBoolDtypesWithTheFix) {
  const std::vector<std::int32_t> int32s = {0, 1, 0, 0};
  const auto i4 = write_raw_npy("i4.npy", "<i4", "(2, 2)", false, int32s);
  const auto message = error_of([&] { load_maps(i4); });
  EXPECT_NE(message.find("i4.npy: unsupported dtype '<i4' (int32) for a risk map"), std::string::npos) << message;
  EXPECT_NE(message.find("use float32 or float64"), std::string::npos) << message;
  EXPECT_NE(message.find("astype('float32')"), std::string::npos) << message;
  EXPECT_EQ(read_npy(i4).values, (std::vector<double>{0, 1, 0, 0}));
  EXPECT_EQ(read_npy(i4).descr, "<i4");
  const std::vector<std::int64_t> int64s = {0, 0, 0, 0};
  EXPECT_NE(error_of([&] { load_map(write_raw_npy("i8.npy", "<i8", "(2, 2)", false, int64s)); })
                .find("unsupported dtype '<i8' (int64)"),
            std::string::npos);
  const std::vector<std::uint8_t> bytes = {0, 1, 0, 1};
  EXPECT_NE(error_of([&] { load_map(write_raw_npy("u1.npy", "|u1", "(2, 2)", false, bytes)); })
                .find("unsupported dtype '|u1' (uint8)"),
            std::string::npos);
  EXPECT_NE(load_error("b1.npy", "|b1", "(1, 2, 2)", bytes).find("unsupported dtype '|b1' (bool)"),
            std::string::npos);
}

// Every dtype read_npy takes converts exactly, signs and the unsigned types' top values included
// (each has its own conversion loop).
TEST(Maps, ReadNpyConvertsEveryDtypeExactly) {
  const auto read = [](const std::string& descr, const auto& values) {
    return read_npy(write_raw_npy("dtype.npy", descr, "(4,)", false, values)).values;
  };
  EXPECT_EQ(read("<f8", std::vector<double>{-0.5, 0.1, 1e300, 0.0}), (std::vector<double>{-0.5, 0.1, 1e300, 0.0}));
  EXPECT_EQ(read("<f4", std::vector<float>{-0.5f, 0.1f, 3e38f, 0.0f}),
            (std::vector<double>{-0.5, double(0.1f), double(3e38f), 0.0}));
  EXPECT_EQ(read("<i8", std::vector<std::int64_t>{-3, 0, 7, std::int64_t{1} << 40}),
            (std::vector<double>{-3, 0, 7, 1099511627776.0}));
  EXPECT_EQ(read("<u8", std::vector<std::uint64_t>{0, 7, std::uint64_t{1} << 63, 3}),
            (std::vector<double>{0, 7, 9223372036854775808.0, 3}));
  EXPECT_EQ(read("<i4", std::vector<std::int32_t>{-2147483647 - 1, -1, 0, 2147483647}),
            (std::vector<double>{-2147483648.0, -1, 0, 2147483647.0}));
  EXPECT_EQ(read("<u4", std::vector<std::uint32_t>{0, 1, 4294967295u, 5}), (std::vector<double>{0, 1, 4294967295.0, 5}));
  EXPECT_EQ(read("|i1", std::vector<std::int8_t>{-128, -1, 0, 127}), (std::vector<double>{-128, -1, 0, 127}));
  EXPECT_EQ(read("|u1", std::vector<std::uint8_t>{0, 1, 200, 255}), (std::vector<double>{0, 1, 200, 255}));
  EXPECT_EQ(read("|b1", std::vector<std::uint8_t>{0, 1, 1, 0}), (std::vector<double>{0, 1, 1, 0}));
}

// numpy reads a header as a Python dict literal, where a repeated key keeps its last value; a
// reader taking the first would see other data in the same file, so a repeat is refused.
TEST(Maps, RejectsRepeatedHeaderKeys) {
  const std::string zeros = bytes_of(std::vector<double>(4, 0.0));
  const auto descr = error_of([&] {
    load_maps(write_npy_with_header(
        "dup.npy", "{'descr': '<f8', 'descr': '<i4', 'fortran_order': False, 'shape': (2, 2), }", zeros));
  });
  EXPECT_NE(descr.find("dup.npy: .npy header repeats the key 'descr' (byte 27)"), std::string::npos) << descr;
  EXPECT_NE(descr.find("re-save the array with numpy.save"), std::string::npos) << descr;
  const auto shape = error_of([&] {
    load_maps(write_npy_with_header(
        "dup2.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), 'shape': (1, 4)}", zeros));
  });
  EXPECT_NE(shape.find("repeats the key 'shape'"), std::string::npos) << shape;
}

// What numpy refuses in a header is refused here too: exactly descr, fortran_order (True or False)
// and shape (a tuple of non-negative integers), nothing after the dict.
TEST(Maps, RejectsHeaderValuesNumpyRefuses) {
  const std::string zeros = bytes_of(std::vector<double>(4, 0.0));
  struct Refused {
    const char* file;
    const char* dict;
    const char* says;  // after "<path>: "
  };
  const Refused refused[] = {
      {"real.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': (2.0, 2), }",
       "bad dimension '2.0' in .npy shape (2.0, 2); dimensions are non-negative integers"},
      {"one.npy", "{'descr': '<f8', 'fortran_order': 1, 'shape': (2, 2), }",
       ".npy header 'fortran_order' is 1, not True or False"},
      {"quoted.npy", "{'descr': '<f8', 'fortran_order': 'True', 'shape': (2, 2), }",
       ".npy header 'fortran_order' is 'True', not True or False"},
      {"list.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': [2, 2], }",
       ".npy header 'shape' is [2, 2], not a tuple"},
      {"int.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': (4), }",
       ".npy header 'shape' is (4), not a tuple"},
      {"neg.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': (2, -2), }", "bad dimension '-2'"},
      {"extra.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), 'x': 1}",
       ".npy header has the unexpected key 'x'"},
      {"after.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), } 7",
       ".npy header has text after its closing '}'"},
      {"nokey.npy", "{'descr': '<f8', 'shape': (2, 2), }", ".npy header has no 'fortran_order' entry"},
      {"struct.npy", "{'descr': [('a', '<f8')], 'fortran_order': False, 'shape': (2, 2), }",
       ".npy header 'descr' is [('a', '<f8')], not a dtype string"},
  };
  for (const auto& [file, dict, says] : refused) {
    const auto path = write_npy_with_header(file, dict, zeros);
    const auto message = error_of([&] { load_maps(path); });
    EXPECT_EQ(message.rfind(path + ": " + says, 0), 0u) << message;
  }
}

// Headers numpy reads are read the same: any key order, either quote, no trailing comma, format
// versions 2 and 3, and Python 2's 'L' on integers in versions 1 and 2.
TEST(Maps, ReadsEveryHeaderNumpyReads) {
  const std::vector<double> values = {0.0, 0.25, 0.5, 1.0};
  const std::string payload = bytes_of(values);
  const std::vector<std::pair<std::string, int>> headers = {
      {"{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), }", 1},
      {"{'shape': (2, 2), 'fortran_order': False, 'descr': '<f8'}", 1},
      {"{\"descr\": \"<f8\", \"fortran_order\": False, \"shape\": (2, 2)}", 1},
      {"{ 'descr' :'<f8',\n\t'fortran_order':False , 'shape':( 2 ,2 , ) , }", 1},
      {"{'descr': '<f8', 'fortran_order': False, 'shape': (2L, 2L), }", 1},
      {"{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), }", 2},
      {"{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), }", 3},
  };
  for (std::size_t i = 0; i < headers.size(); ++i) {
    const auto& [dict, version] = headers[i];
    const auto path = write_npy_with_header("ok" + std::to_string(i) + ".npy", dict, payload, version);
    EXPECT_EQ(load_map(path).risk, values) << dict << " (version " << version << ")";
  }
  // Python 3 has no 'L' suffix: a version 3 header with one is refused.
  const auto v3 =
      write_npy_with_header("long3.npy", "{'descr': '<f8', 'fortran_order': False, 'shape': (2L, 2), }", payload, 3);
  EXPECT_NE(error_of([&] { load_map(v3); }).find("bad dimension '2L'"), std::string::npos);
}

// numpy reads format versions 1.0, 2.0 and 3.0 and refuses every other (numpy.lib.format's
// _check_version): a minor byte other than 0 is refused too, not read as its major version.
TEST(Maps, RefusesFormatVersionsNumpyRefuses) {
  const std::string payload = bytes_of(std::vector<double>(4, 0.0));
  const std::string dict = "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), }";
  const std::vector<std::pair<int, int>> versions = {{1, 1}, {2, 1}, {3, 1}, {1, 255}, {0, 0}, {4, 0}, {255, 0}};
  for (const auto& [major, minor] : versions) {
    const std::string version = std::to_string(major) + "." + std::to_string(minor);
    const auto path = write_npy_with_header("v" + version + ".npy", dict, payload, major, minor);
    const auto message = error_of([&] { load_maps(path); });
    EXPECT_NE(message.find(path + ": unsupported .npy format version " + version), std::string::npos) << message;
    EXPECT_NE(message.find("re-save the array with numpy.save"), std::string::npos) << message;
  }
  for (const int major : {1, 2, 3}) {  // x.0 reads
    const auto path = write_npy_with_header(std::to_string(major) + ".0.npy", dict, payload, major, 0);
    EXPECT_EQ(load_map(path).risk, std::vector<double>(4, 0.0)) << major;
  }
}

// What the header decides is checked before any of the payload is read: a stack past the cap, a
// map past the planner's size, a dtype or rank no map has, a payload past the read limit. Each
// file here holds 32 bytes of data, so a reader that read first would complain of truncation.
TEST(Maps, RefusesByTheHeaderBeforeReadingThePayload) {
  const std::vector<double> few(4, 0.0);
  const auto stack = load_error("stack.npy", "<f4", "(17, 4096, 4096)", few);
  EXPECT_NE(stack.find("stack.npy: 17 maps of 4096 x 4096 are more than the 268435456 cells one stack "
                       "may hold; use fewer maps per file"),
            std::string::npos)
      << stack;
  const auto wide = load_error("wide.npy", "<f8", "(2, 4097, 4096)", few);
  EXPECT_NE(wide.find("wide.npy: a 4097 x 4096 map is larger than the 16777216 cells"), std::string::npos) << wide;
  const auto ints = load_error("ints.npy", "<i4", "(64, 64)", few);
  EXPECT_NE(ints.find("ints.npy: unsupported dtype '<i4' (int32) for a risk map"), std::string::npos) << ints;
  const auto rank = load_error("rank4.npy", "<f8", "(2, 2, 2, 2)", few);
  EXPECT_NE(rank.find("expected one map (m, n) or a stack (k, m, n)"), std::string::npos) << rank;
  const auto empty = load_error("empty3.npy", "<f8", "(0, 64, 64)", few);
  EXPECT_NE(empty.find("the array is empty"), std::string::npos) << empty;
  // read_npy's own limit, by the size the header implies (any array, not only maps).
  const auto path = write_raw_npy("long.npy", "<f8", "(1000,)", false, few);
  const auto limit = error_of([&] { read_npy(path, 4096); });
  EXPECT_NE(limit.find(path + ": .npy shape (1000,) of '<f8' needs 8000 bytes after the 128 of the header, "
                              "more than the 4096 this input may hold"),
            std::string::npos)
      << limit;
  // The largest element count read_npy takes, whose size with the header would wrap around.
  const auto wrap = write_raw_npy("wrap.npy", "<f8", "(2305843009213693951,)", false, few);
  EXPECT_NE(error_of([&] { read_npy(wrap, 4096); }).find("needs 18446744073709551608 bytes"), std::string::npos);
  // Within the limits, a short payload is still truncated data.
  EXPECT_NE(load_error("short2.npy", "<f8", "(2, 4)", few).find("truncated data: shape needs 64 bytes, file has 32"),
            std::string::npos);
}

// Out of range by one ulp must print as out of range: "value 1 ... is outside [0, 1]" contradicts
// itself, so values are printed with every digit needed to read them back exactly.
TEST(Maps, OutOfRangeValuesPrintEveryDigit) {
  const std::vector<double> above = {0.0, 0.0, 0.0, std::nextafter(1.0, 2.0)};
  const auto f8 = load_error("ulp.npy", "<f8", "(2, 2)", above);
  EXPECT_NE(f8.find("ulp.npy: value 1.0000000000000002 at (1, 1) is outside [0, 1]"), std::string::npos) << f8;
  const std::vector<float> above32 = {0.0f, 1.0000001f, 0.0f, 0.0f};
  const auto f4 = load_error("ulp32.npy", "<f4", "(2, 2)", above32);
  EXPECT_NE(f4.find("value 1.0000001192092896 at (0, 1) is outside [0, 1]"), std::string::npos) << f4;
  const std::vector<double> below = {-1e-300, 0.0, 0.0, 0.0};
  const auto tiny = load_error("tiny.npy", "<f8", "(2, 2)", below);
  EXPECT_NE(tiny.find("value -1e-300 at (0, 0) is outside [0, 1]"), std::string::npos) << tiny;
  const auto text = error_of([] { load_map(write_text("ulp.txt", "0 0\n0 1.0000000000000002\n")); });
  EXPECT_NE(text.find("ulp.txt: value 1.0000000000000002 at (1, 1) is outside [0, 1]"), std::string::npos) << text;
}

TEST(Maps, IndexOutOfRangeNamesTheValidRange) {
  const std::vector<double> values(8, 0.0);
  const auto path = write_raw_npy("two.npy", "<f8", "(2, 2, 2)", false, values);
  EXPECT_NE(error_of([&] { load_map(path, 2); }).find("--index 0..1"), std::string::npos);
}

// load_map(path, K) streams the stack, keeping map K only: it gives the map load_maps gives, in C
// and Fortran order and in both float dtypes, and still reports a bad value in any other map, with
// load_maps' message. The stack is larger than one streamed chunk (65,536 values), so maps and bad
// values straddle chunk boundaries.
TEST(Maps, OneMapOfAStackIsTheMapTheWholeStackHolds) {
  const std::size_t k = 7, m = 97, n = 101;  // 68,579 values: two chunks, the boundary in map 6
  std::vector<double> c_order(k * m * n);
  for (std::size_t i = 0; i < c_order.size(); ++i) c_order[i] = static_cast<double>(i % 1000) / 999.0;
  std::vector<double> f_order(c_order.size());
  for (std::size_t i = 0; i < k; ++i)
    for (std::size_t x = 0; x < m; ++x)
      for (std::size_t y = 0; y < n; ++y) f_order[i + k * (x + m * y)] = c_order[(i * m + x) * n + y];
  const std::vector<float> c_float(c_order.begin(), c_order.end());
  const std::vector<std::string> paths = {
      write_raw_npy("stream-c.npy", "<f8", "(7, 97, 101)", false, c_order),
      write_raw_npy("stream-f.npy", "<f8", "(7, 97, 101)", true, f_order),
      write_raw_npy("stream-c32.npy", "<f4", "(7, 97, 101)", false, c_float)};
  for (const std::string& path : paths) {
    const auto all = load_maps(path);
    ASSERT_EQ(all.size(), k) << path;
    for (int index : {0, 5, 6}) {
      const RiskMap one = load_map(path, index);
      EXPECT_EQ(one.rows, static_cast<int>(m)) << path;
      EXPECT_EQ(one.cols, static_cast<int>(n)) << path;
      EXPECT_EQ(one.risk, all[static_cast<std::size_t>(index)].risk) << path << ", map " << index;
    }
  }
  // A bad value just past the first chunk (map 6, cell 65,536 - 6 * 9,797 = 6,754: (66, 88)) and
  // one in the first map: the same message from either loader, whichever map is kept.
  for (const std::size_t bad : {std::size_t{65536}, std::size_t{0}}) {
    std::vector<double> broken = c_order;
    broken[bad] = 1.5;
    const auto path = write_raw_npy("stream-bad.npy", "<f8", "(7, 97, 101)", false, broken);
    const std::string whole = error_of([&] { load_maps(path); });
    EXPECT_NE(whole.find(bad == 0 ? "map 0: value 1.5 at (0, 0)" : "map 6: value 1.5 at (66, 88)"),
              std::string::npos)
        << whole;
    for (int index : {0, 3, 6}) EXPECT_EQ(error_of([&] { load_map(path, index); }), whole);
  }
  // A payload cut short in the second chunk: the streamed read says how many bytes it found.
  const auto cut = write_raw_npy("stream-cut.npy", "<f8", "(7, 97, 101)", false, c_order, 800);
  const std::string short_message = error_of([&] { load_map(cut, 2); });
  EXPECT_NE(short_message.find("shape needs 548632 bytes, file has 547832"), std::string::npos)
      << short_message;
  EXPECT_EQ(error_of([&] { load_maps(cut); }), short_message);
}

// A chooser keeps the maps it names, in order, after seeing the count; it may refuse the count;
// indices that fall or leave the stack are a programming error.
TEST(Maps, AChooserKeepsTheMapsItNames) {
  std::vector<double> values(5 * 2 * 2);
  for (std::size_t i = 0; i < values.size(); ++i) values[i] = static_cast<double>(i) / 20.0;
  const auto path = write_raw_npy("choose.npy", "<f8", "(5, 2, 2)", false, values);
  int seen = 0;
  const auto kept = load_maps(path, [&](int count) {
    seen = count;
    return std::vector<int>{1, 4};
  });
  EXPECT_EQ(seen, 5);
  ASSERT_EQ(kept.size(), 2u);
  EXPECT_DOUBLE_EQ(kept[0].risk[0], 4.0 / 20.0);
  EXPECT_DOUBLE_EQ(kept[1].risk[3], 19.0 / 20.0);
  EXPECT_TRUE(load_maps(path, [](int) { return std::vector<int>{}; }).empty());
  EXPECT_THROW(load_maps(path, [](int) { return std::vector<int>{3, 2}; }), std::logic_error);
  EXPECT_THROW(load_maps(path, [](int) { return std::vector<int>{5}; }), std::logic_error);
  EXPECT_NE(error_of([&] {
              load_maps(path, [](int count) -> std::vector<int> {
                throw InputError("refused " + std::to_string(count));
              });
            }).find("refused 5"),
            std::string::npos);
  const auto text = write_text("choose.txt", "0 0.5\n1 0\n");
  EXPECT_EQ(load_maps(text, [](int count) {
              EXPECT_EQ(count, 1);
              return std::vector<int>{0};
            }).size(),
            1u);
}

// Under a name without .npy the content decides: a renamed .npy and one piped through a FIFO (as
// /dev/stdin would be) load as the .npy does, and text through a FIFO loads as text.
TEST(Maps, ANpyUnderAnotherNameOrThroughAPipeIsStillANpy) {
  std::vector<double> values(3 * 2 * 4);
  for (std::size_t i = 0; i < values.size(); ++i) values[i] = static_cast<double>(i) / 30.0;
  const auto npy = write_raw_npy("renamed.npy", "<f8", "(3, 2, 4)", false, values);
  const auto expected = load_maps(npy);
  const auto renamed = (temp_dir() / "renamed.maps").string();
  std::filesystem::copy_file(npy, renamed, std::filesystem::copy_options::overwrite_existing);
  const auto from_renamed = load_maps(renamed);
  ASSERT_EQ(from_renamed.size(), 3u);
  for (std::size_t i = 0; i < 3; ++i) EXPECT_EQ(from_renamed[i].risk, expected[i].risk);
  EXPECT_EQ(load_map(renamed, 2).risk, expected[2].risk);

  std::ifstream file(npy, std::ios::binary);
  const std::string npy_bytes((std::istreambuf_iterator<char>(file)), std::istreambuf_iterator<char>());
  const auto through_pipe = [](const std::string& bytes) {
    const auto fifo = (temp_dir() / "maps.fifo").string();
    std::filesystem::remove(fifo);
    EXPECT_EQ(::mkfifo(fifo.c_str(), 0600), 0);
    std::thread writer([&] { std::ofstream(fifo, std::ios::binary) << bytes; });
    std::vector<RiskMap> maps;
    try {
      maps = load_maps(fifo);
    } catch (...) {
      writer.join();
      throw;
    }
    writer.join();
    return maps;
  };
  const auto piped = through_pipe(npy_bytes);
  ASSERT_EQ(piped.size(), 3u);
  for (std::size_t i = 0; i < 3; ++i) EXPECT_EQ(piped[i].risk, expected[i].risk);
  const auto text = through_pipe("0 0.5\n0.25 1\n");
  ASSERT_EQ(text.size(), 1u);
  EXPECT_EQ(text[0].rows, 2);
  EXPECT_DOUBLE_EQ(text[0].risk[1], 0.5);
  // Cut short in the pipe: the .npy message, not a text one.
  const std::string cut = error_of([&] { through_pipe(npy_bytes.substr(0, npy_bytes.size() - 8)); });
  EXPECT_NE(cut.find("truncated data"), std::string::npos) << cut;
}

TEST(Maps, SplitKeepsMapsOfTheNamedSplit) {
  const std::vector<double> values(3 * 4, 0.0);
  const auto path = write_raw_npy("three.npy", "<f8", "(3, 2, 2)", false, values);
  write_text("three-split.txt", "train a\ntest b\ntrain c\n");
  EXPECT_EQ(split_indices(path, "train", 3), (std::vector<int>{0, 2}));
  EXPECT_EQ(split_indices(path, "test", 3), (std::vector<int>{1}));
  EXPECT_TRUE(split_indices(path, "val", 3).empty());
  EXPECT_NE(error_of([&] { split_indices(path, "train", 4); }).find("one line per map"), std::string::npos);
  EXPECT_NE(error_of([&] { split_indices(path, "dev", 3); }).find("use train, val or test"), std::string::npos);
  const auto lonely = write_raw_npy("lonely.npy", "<f8", "(3, 2, 2)", false, values);
  EXPECT_NE(error_of([&] { split_indices(lonely, "train", 3); }).find("lonely-split.txt"), std::string::npos);
}

// A split file saved by Notepad starts with a UTF-8 byte-order mark: its first line was refused
// as "starts with 'train'" (the mark invisible in the message), where text maps skip it.
TEST(Maps, SplitFileMayStartWithAByteOrderMark) {
  const std::vector<double> values(2 * 4, 0.0);
  const auto path = write_raw_npy("marked.npy", "<f8", "(2, 2, 2)", false, values);
  write_text("marked-split.txt", "\xef\xbb\xbftrain\r\ntest\r\n");
  EXPECT_EQ(split_indices(path, "train", 2), (std::vector<int>{0}));
  EXPECT_EQ(split_indices(path, "test", 2), (std::vector<int>{1}));
  // Saved as UTF-16 (PowerShell's default), it is named as such, with how to save it as UTF-8.
  write_text("marked-split.txt", std::string("\xff\xfet\0r\0a\0i\0n\0\n\0", 14));
  EXPECT_NE(error_of([&] { split_indices(path, "train", 2); }).find("marked-split.txt: is UTF-16 text"),
            std::string::npos);
}

TEST(Maps, SeedSplitsMatchTheirStacks) {
  for (const std::string name : {"random", "wind"}) {
    const std::string path = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/" + name + ".npy";
    const auto maps = load_maps(path);
    const auto train = split_indices(path, "train", static_cast<int>(maps.size()));
    const auto val = split_indices(path, "val", static_cast<int>(maps.size()));
    const auto test = split_indices(path, "test", static_cast<int>(maps.size()));
    EXPECT_EQ(train.size() + val.size() + test.size(), maps.size()) << name;
    EXPECT_FALSE(test.empty()) << name;
  }
}

// Error messages quote bytes from damaged files: control characters and bytes outside
// well-formed UTF-8 become \xNN; well-formed UTF-8 (a file name in any script) stays.
TEST(InputErrorText, EscapesWhatWouldGarbleTheLine) {
  EXPECT_EQ(printable_text("plain 'text' (1, 2)"), "plain 'text' (1, 2)");
  EXPECT_EQ(printable_text("caf\xc3\xa9 \xe2\x82\xac \xf0\x9f\x9a\x81"), "caf\xc3\xa9 \xe2\x82\xac \xf0\x9f\x9a\x81");
  EXPECT_EQ(printable_text("a\nb\tc\x7f"), "a\\x0ab\\x09c\\x7f");
  EXPECT_EQ(printable_text("lone \xc3 and \xad" "2"), "lone \\xc3 and \\xad2");
  EXPECT_EQ(printable_text("overlong \xc0\x80, surrogate \xed\xa0\x80"),
            "overlong \\xc0\\x80, surrogate \\xed\\xa0\\x80");
  EXPECT_EQ(printable_text("cut \xe2\x82"), "cut \\xe2\\x82");
  EXPECT_EQ(printable_text(std::string("nul\0here", 8)), "nul\\x00here");
  EXPECT_STREQ(InputError("bad \xff" " byte").what(), "bad \\xff byte");
}

// A message quoting a megabyte of a damaged file (an unterminated JSON string, a CSV field) was a
// megabyte long; now its middle goes, the file's name at the start and the fix at the end stay,
// and the cuts never split a character or an \xNN escape.
TEST(InputErrorText, LongMessagesLoseTheirMiddle) {
  const std::string start = "queries.csv: line 2, column 'sx': '";
  const std::string end = "' is not an integer";
  const std::string what = InputError(start + std::string(5000000, '7') + end).what();
  EXPECT_LE(what.size(), kMaxMessageBytes + 40);
  EXPECT_TRUE(what.starts_with(start)) << what.substr(0, 100);
  EXPECT_TRUE(what.ends_with("7" + end)) << what.substr(what.size() - 100);
  EXPECT_NE(what.find(" [... 4998054 bytes left out ...] "), std::string::npos);
  for (const std::string unit : {"\xc3\xa9", "\x01", "\xe2\x82\xac"}) {
    for (std::size_t pad = 0; pad < 4; ++pad) {
      std::string text = std::string(pad, '.');
      while (text.size() < 9000) text += unit;
      const std::string shortened = InputError(text).what();
      EXPECT_EQ(printable_text(shortened), shortened) << "a UTF-8 sequence was split";
      const std::size_t gap = shortened.find(" [... ");
      ASSERT_NE(gap, std::string::npos);
      const std::string after = shortened.substr(shortened.find(" ...] ") + 6);
      if (unit == "\x01") {  // the escapes stay whole on both sides of the gap
        EXPECT_EQ(shortened.substr(gap - 4, 4), "\\x01");
        EXPECT_EQ(after.substr(0, 4), "\\x01");
      }
    }
  }
  const std::string short_message(kMaxMessageBytes, 'a');
  EXPECT_EQ(InputError(short_message).what(), short_message);
}

// One formatter for every number a message quotes (the transformer config and weights messages
// had their own): shortest exact text in the value's own precision, and NaN whatever its sign.
TEST(InputErrorText, ExactNumberIsShortestInItsOwnPrecision) {
  EXPECT_EQ(exact_number(std::nextafter(1.0, 2.0)), "1.0000000000000002");
  EXPECT_EQ(exact_number(0.9), "0.9");
  EXPECT_EQ(exact_number(-5.0), "-5");
  EXPECT_EQ(exact_number(1e-5f), "1e-05");  // not 9.999999747378752e-06, as a double would print
  EXPECT_EQ(exact_number(-1e-30f), "-1e-30");
  EXPECT_EQ(exact_number(std::nextafter(1.0f, 2.0f)), "1.0000001");
  EXPECT_EQ(exact_number(std::numeric_limits<float>::infinity()), "inf");
  EXPECT_EQ(exact_number(-std::numeric_limits<double>::infinity()), "-inf");
  for (const double nan : {std::numeric_limits<double>::quiet_NaN(), -std::numeric_limits<double>::quiet_NaN()}) {
    EXPECT_EQ(exact_number(nan), "NaN");
    EXPECT_EQ(exact_number(static_cast<float>(nan)), "NaN");
  }
}

}  // namespace
}  // namespace riskstar
