// City layouts for the wind simulator (generator, MovingAI / PGM / text loaders) and `riskstar wind`.
#include <gtest/gtest.h>

#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>

#include <sys/wait.h>

#include "engine/city_layout.h"
#include "engine/errors.h"
#include "engine/npy.h"

namespace riskstar {
namespace {

// Per process: ctest runs tests in parallel, and two of them share the stderr file name.
std::string temp_path(const std::string& name) {
  return (std::filesystem::temp_directory_path() /
          ("riskstar_wind_" + std::to_string(::getpid()) + "_" + name)).string();
}

std::string write_file(const std::string& name, const std::string& content) {
  const std::string path = temp_path(name);
  std::ofstream(path, std::ios::binary) << content;
  return path;
}

std::string error_of(const std::string& path) {
  try {
    load_city_layout(path);
  } catch (const InputError& error) {
    return error.what();
  }
  return "";
}

// Loading `path` throws an InputError whose message holds `fragment`.
void expect_refused(const std::string& path, const std::string& fragment) {
  const std::string message = error_of(path);
  EXPECT_NE(message.find(fragment), std::string::npos) << path << ": missing '" << fragment << "' in: " << message;
}

TEST(CityLayout, GeneratorIsSeededAndCoversWhatItIsAskedTo) {
  const CityLayout a = generate_city(7, 16, 16), b = generate_city(7, 16, 16), c = generate_city(8, 16, 16);
  EXPECT_EQ(a.height, b.height);
  EXPECT_NE(a.height, c.height);
  CityOptions options;
  int covered = 0;
  for (double h : a.height) {
    if (h > 0.0) {
      ++covered;
      EXPECT_GE(h, options.min_height);
    }
  }
  EXPECT_NEAR(covered / 256.0, options.footprint_coverage, 2.0 / 256);
  // Heights vary between buildings (log-normal), so the assessment height changes what is solid.
  int solid_low = 0, solid_high = 0;
  for (int cell = 0; cell < a.cells(); ++cell) {
    solid_low += a.solid_at(cell, 10.0);
    solid_high += a.solid_at(cell, 40.0);
  }
  EXPECT_GT(solid_low, solid_high);
  EXPECT_THROW(generate_city(1, 0, 5), InputError);
  for (double median : {0.0, -1.0, std::nan("")}) {  // each once gave a city of 3 m buildings
    CityOptions bad;
    bad.median_height = median;
    EXPECT_THROW(generate_city(1, 8, 8, bad), InputError) << median;
  }
}

TEST(CityLayout, LoadsMovingAiMaps) {
  const std::string path = write_file("city.map", "type octile\nheight 2\nwidth 4\nmap\n.@T.\nGOWS\n");
  const CityLayout city = load_city_layout(path);
  ASSERT_EQ(city.rows, 2);
  ASSERT_EQ(city.cols, 4);
  EXPECT_EQ(city.at(0, 0), 0.0);
  EXPECT_TRUE(std::isinf(city.at(0, 1)));
  EXPECT_EQ(city.at(0, 2), LayoutFileOptions{}.tree_height);
  EXPECT_TRUE(std::isinf(city.at(1, 1)));
  EXPECT_EQ(city.at(1, 2), 0.0);  // water is open air for a drone
  const std::string bad = write_file("bad.map", "type octile\nheight 1\nwidth 3\nmap\n.X.\n");
  expect_refused(bad, "unknown terrain 'X'");
  const std::string short_map = write_file("short.map", "type octile\nheight 3\nwidth 2\nmap\n..\n..\n");
  expect_refused(short_map, "header says 3");
}

TEST(CityLayout, LoadsAsciiAndBinaryPgm) {
  const std::string ascii = write_file("city.pgm", "P2\n# heights\n3 2\n255\n0 10 20\n30 40 255\n");
  const CityLayout a = load_city_layout(ascii);
  ASSERT_EQ(a.rows, 2);
  ASSERT_EQ(a.cols, 3);
  EXPECT_EQ(a.at(0, 1), 10.0);
  EXPECT_EQ(a.at(1, 2), 255.0);
  std::string binary = "P5\n3 2\n255\n";
  for (unsigned char v : {0, 10, 20, 30, 40, 255}) binary.push_back(static_cast<char>(v));
  const CityLayout b = load_city_layout(write_file("city_bin.pgm", binary));
  EXPECT_EQ(a.height, b.height);
  LayoutFileOptions half;
  half.pgm_metres_per_level = 0.5;
  EXPECT_EQ(load_city_layout(ascii, half).at(1, 0), 15.0);
  const std::string truncated = write_file("trunc.pgm", "P5\n3 2\n255\n\x01\x02");
  expect_refused(truncated, "truncated");
  // A header's size is checked before its cells are allocated: these were std::bad_alloc and
  // std::out_of_range, reported as internal errors.
  const std::string huge = write_file("huge.pgm", "P2\n100000 100000\n255\n");
  expect_refused(huge, "100000 x 100000 map is larger than");
  const std::string past_long = write_file("past_long.pgm", "P2\n99999999999999999999 2\n255\n");
  expect_refused(past_long, "the width 99999999999999999999 is too large");
  const std::string junk_width = write_file("junk_width.pgm", "P2\n2x 2\n255\n0 1\n2 3\n");
  expect_refused(junk_width, "the width '2x' is not a whole number");
  const std::string wide = write_file("wide.map", "type octile\nheight 5000\nwidth 5000\nmap\n");
  expect_refused(wide, "5000 x 5000 map is larger than");
}

TEST(CityLayout, LoadsTextGridsAndRoundTrips) {
  const std::string path = write_file("city.txt", "# metres\n0, 12.5, 0\n40 0 inf\n");
  const CityLayout city = load_city_layout(path);
  ASSERT_EQ(city.rows, 2);
  EXPECT_EQ(city.at(0, 1), 12.5);
  EXPECT_TRUE(std::isinf(city.at(1, 2)));
  const std::string copy = temp_path("copy.txt");
  save_city_layout(copy, city);
  EXPECT_EQ(load_city_layout(copy).height, city.height);
  const std::string ragged = write_file("ragged.txt", "0 1 2\n3 4\n");
  expect_refused(ragged, "has 2 values, the first row has 3");
  const std::string negative = write_file("negative.txt", "0 -3\n");
  expect_refused(negative, "must be >= 0");
  expect_refused(temp_path("does_not_exist.txt"), "cannot open");
}

// A missing height between separators is a missing cell, as in text risk maps: "0,,40" was a
// row of two heights, and a grid with the gap in every row loaded one column narrower.
TEST(CityLayout, EmptyTextGridFieldsAreRefusedWithTheirPosition) {
  const std::string gap = write_file("gap-city.csv", "0,,40\n0,,40\n");
  expect_refused(gap, "gap-city.csv: line 1, field 2 is empty; every cell needs a height");
  const std::string trailing = write_file("trail-city.csv", "0,40\n0;40;\n");
  expect_refused(trailing, "trail-city.csv: line 2, field 3 is empty");
  const std::string leading = write_file("lead-city.csv", " ,0,40\n");
  expect_refused(leading, "lead-city.csv: line 1, field 1 is empty");
  const CityLayout spaced = load_city_layout(write_file("spaced-city.csv", "0 , 40\n\t5;\t6\n"));
  EXPECT_EQ(spaced.height, (std::vector<double>{0, 40, 5, 6}));
}

// A layout saved by Notepad starts with a UTF-8 byte-order mark: its first height was refused as
// "'0' is not a number" (the mark invisible in the message), where text maps skip it.
TEST(CityLayout, LayoutsMayStartWithAByteOrderMark) {
  const CityLayout grid = load_city_layout(write_file("marked-city.txt", "\xef\xbb\xbf" "0 40\r\n5 0\r\n"));
  EXPECT_EQ(grid.height, (std::vector<double>{0, 40, 5, 0}));
  const CityLayout movingai =
      load_city_layout(write_file("marked-city.map", "\xef\xbb\xbftype octile\nheight 1\nwidth 2\nmap\n.@\n"));
  EXPECT_EQ(movingai.cols, 2);
  EXPECT_TRUE(std::isinf(movingai.at(0, 1)));
}

// A MovingAI header value with more after the integer was read up to it: "height 3.5" as 3,
// "height 3x" as 3, "height 3 4" as 3.
TEST(CityLayout, MovingAiHeaderValuesAreWholeIntegers) {
  for (const std::string header : {"height 3.5", "height 3x", "height 3 4"}) {
    const std::string path =
        write_file("junk-header.map", "type octile\n" + header + "\nwidth 3\nmap\n...\n...\n...\n");
    const std::string message = "junk-header.map: line 2: '" + header + "' needs a positive integer after 'height'";
    expect_refused(path, message);
  }
  const std::string spaced = write_file("spaced-header.map", "type octile\nheight  1 \r\nwidth 2\t\nmap\n..\n");
  EXPECT_EQ(load_city_layout(spaced).cols, 2);
}

// A plain (P2) PGM holds one image: values past its width x height were dropped without a word.
TEST(CityLayout, PlainPgmWithValuesPastItsSizeIsRefused) {
  const std::string extra = write_file("extra.pgm", "P2\n3 1\n255\n0 1 2\n4\n");
  expect_refused(extra, "extra.pgm: PGM raster has more than the 3 values its header announces (width 3, "
                        "height 1; the first extra at byte 17)");
  const std::string trailing = write_file("trailing.pgm", "P2\n2 2\n255\n0 1\n2 3\r\n# done\n\n");
  EXPECT_EQ(load_city_layout(trailing).height, (std::vector<double>{0, 1, 2, 3}));
}

// A P2 value with something after its digits ("1.5") is that value, at its own row and column: it
// was reported as the next value ('.5' at column 2 for the 1.5 at column 1), or as an extra value
// at some byte when it was the last.
TEST(CityLayout, PlainPgmValueWithAFractionIsReportedWhereItIs) {
  const std::string middle = write_file("fraction.pgm", "P2\n3 2\n255\n0 10 20\n30 1.5 255\n");
  expect_refused(middle, "fraction.pgm: PGM value 4 (row 1, column 1) is '1.5', not a gray level; "
                         "a P2 raster holds whole numbers 0..255");
  const std::string last = write_file("fraction-last.pgm", "P2\n3 2\n255\n0 10 20\n30 40 1.5\n");
  expect_refused(last, "fraction-last.pgm: PGM value 5 (row 1, column 2) is '1.5', not a gray level");
  const std::string letters = write_file("letters.pgm", "P2\n3 1\n255\n0 10abc 20\n");
  expect_refused(letters, "PGM value 1 (row 0, column 1) is '10abc'");
  // A comment right after a value is still a comment.
  EXPECT_EQ(load_city_layout(write_file("comment.pgm", "P2\n2 1\n255\n5# five\n7\n")).height,
            (std::vector<double>{5, 7}));
}

// strtod stops at a NUL byte as at the end of the text: "50", NUL, "7" was read as 50 metres.
TEST(CityLayout, ANulByteInsideAHeightIsRefused) {
  const std::string path = write_file("nul-city.txt", std::string("0 50\0" "7\n", 7));
  expect_refused(path, "nul-city.txt: line 1 (x = 0, y = 1): '50\\x007' is not a number");
}

// A text grid of more cells than a layout may have was read whole before any size check: a
// gigabyte of one-value lines took 30 GB. It stops at the first height past the limit.
TEST(CityLayout, TextGridPastTheCellLimitIsRefusedWhileReading) {
  std::string lines;
  lines.reserve(2 * ((std::size_t{1} << 24) + 1));
  for (std::size_t i = 0; i <= (std::size_t{1} << 24); ++i) lines += "0\n";
  const std::string path = write_file("tall-city.txt", lines);
  expect_refused(path, "tall-city.txt: more than 16777216 heights; a layout has at most that many "
                       "cells (4096 x 4096)");
  std::filesystem::remove(path);
}

// Runs the binary; returns its exit status and fills `stderr_text`.
int run_riskstar(const std::string& arguments, std::string& stderr_text) {
  const std::string log = temp_path("cli_stderr.txt");
  const std::string command = std::string(RISKSTAR_BINARY) + " " + arguments + " 2> " + log;
  const int status = std::system(command.c_str());
  std::ifstream in(log);
  stderr_text.assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

TEST(WindCommand, WritesAStackOfMapsWithProgress) {
  const std::string out = temp_path("cli_maps.npy");
  std::string err;
  ASSERT_EQ(run_riskstar("wind --random-city 3 --size 5,6 --speed 6 --height 25 --count 2 --threads 2 "
                         "--nodes-per-cell 4 --out " + out, err), 0) << err;
  const NpyArray maps = read_npy(out);
  ASSERT_EQ(maps.shape, (std::vector<std::size_t>{2, 5, 6}));
  for (double r : maps.values) {
    EXPECT_GE(r, 0.0);
    EXPECT_LE(r, 1.0);
  }
  EXPECT_NE(err.find("wind: 2/2 maps"), std::string::npos) << err;
}

TEST(WindCommand, BadInputExitsTwoWithAClearMessage) {
  std::string err;
  EXPECT_EQ(run_riskstar("wind --layout " + temp_path("missing.map") + " --speed 5 --height 30 --out " +
                         temp_path("x.npy"), err), 2);
  EXPECT_NE(err.find("cannot open the layout file"), std::string::npos) << err;
  const std::string layout = write_file("cli.txt", "0 0\n0 50\n");
  EXPECT_EQ(run_riskstar("wind --layout " + layout + " --count 3 --speed 5 --height 30 --out " + temp_path("x.npy"), err), 2);
  EXPECT_NE(err.find("needs --random-city"), std::string::npos) << err;
  EXPECT_EQ(run_riskstar("wind --random-city 1 --speed 5 --height 0.5 --out " + temp_path("x.npy"), err), 2);
  EXPECT_NE(err.find("roughness length"), std::string::npos) << err;
  EXPECT_EQ(run_riskstar("wind --speed 5 --height 30 --out " + temp_path("x.npy"), err), 2);
  EXPECT_NE(err.find("--layout FILE or --random-city SEED"), std::string::npos) << err;
  EXPECT_EQ(run_riskstar("wind --random-city 1 --size 8,8 --speed 5 --height 30 --median-height -1 --out " +
                         temp_path("x.npy"), err), 2);
  EXPECT_NE(err.find("median building height"), std::string::npos) << err;
}

}  // namespace
}  // namespace riskstar
