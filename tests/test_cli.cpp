// The `riskstar` command end to end: plan/solve output formats and every bad-input class
// (one clear message naming the file, position and fix, and a nonzero exit).
#include <gtest/gtest.h>

#include "test_support.h"

#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <iterator>
#include <filesystem>
#include <fstream>

#include <nlohmann/json.hpp>

#include "kernels/transformer_config.h"
#include "tools/out_of_memory.h"

namespace {

using riskstar::test_support::CommandRun;
using riskstar::test_support::run_riskstar;

std::string temp_file(const std::string& name, const std::string& text) {
  auto dir = std::filesystem::temp_directory_path() / ("riskstar_cli_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const auto path = (dir / name).string();
  std::ofstream(path) << text;
  return path;
}

// The first `count` lines of a file, "" for each one it lacks (a results CSV's header and rows).
std::vector<std::string> lines_of(const std::string& path, int count) {
  std::ifstream in(path);
  std::vector<std::string> lines(static_cast<std::size_t>(count));
  for (std::string& line : lines) std::getline(in, line);
  return lines;
}

// The first line of a file (to check that a refused command left an input as it was).
std::string first_line_of(const std::string& path) { return lines_of(path, 1)[0]; }

// The paper's 2 x 2 example: g00 R = 0, g01 R = 0.1, g10 R = 0.05, g11 R = 0.05.
const std::string kExample = "0 0.1\n0.05 0.05\n";

void expect_error(const std::string& arguments, const std::vector<std::string>& fragments) {
  const CommandRun run = run_riskstar(arguments);
  EXPECT_NE(run.status, 0) << arguments << "\n" << run.output;
  for (const auto& fragment : fragments) {
    EXPECT_NE(run.output.find(fragment), std::string::npos) << "missing '" << fragment << "' in: " << run.output;
  }
  // One line, no stack trace or abort.
  EXPECT_LE(std::count(run.output.begin(), run.output.end(), '\n'), 3) << run.output;
}

TEST(Cli, PlanPrintsJsonWithTheDocumentedKeys) {
  const auto map = temp_file("example.txt", kExample);
  const CommandRun run = run_riskstar("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --json");
  ASSERT_EQ(run.status, 0) << run.output;
  const auto json = nlohmann::json::parse(run.output);
  EXPECT_TRUE(json["found"].get<bool>());
  EXPECT_EQ(json["moves"].get<int>(), 2);
  EXPECT_NEAR(json["safety"].get<double>(), 0.9025, 1e-12);
  EXPECT_EQ(json["path"], nlohmann::json::parse("[[0,0],[1,0],[1,1]]"));
  for (const char* key : {"expanded", "generated", "heuristic_us", "search_us"}) EXPECT_TRUE(json.contains(key));
}

// A "no path" answer says whether buildings separate start and goal (no threshold helps) or every
// route is below the threshold; --json says it as route_exists.
TEST(Cli, PlanSaysWhetherBuildingsCutTheGoalOff) {
  const auto walled = temp_file("walled.txt", "0 1 0\n1 0 0\n0 0 0\n");
  const CommandRun cut = run_riskstar("plan --map " + walled + " --start 0,0 --goal 2,2 --min-safety 0.5");
  ASSERT_EQ(cut.status, 0) << cut.output;
  EXPECT_NE(cut.output.find("no path: buildings cut (0,0) off from (2,2)"), std::string::npos) << cut.output;
  const CommandRun cut_json =
      run_riskstar("plan --map " + walled + " --start 0,0 --goal 2,2 --min-safety 0.5 --json");
  ASSERT_EQ(cut_json.status, 0) << cut_json.output;
  EXPECT_EQ(nlohmann::json::parse(cut_json.output)["route_exists"], false) << cut_json.output;

  const auto map = temp_file("example3.txt", kExample);
  const CommandRun unsafe = run_riskstar("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.95 --json");
  ASSERT_EQ(unsafe.status, 0) << unsafe.output;
  const auto json = nlohmann::json::parse(unsafe.output);
  EXPECT_EQ(json["status"], "no_path");
  EXPECT_EQ(json["route_exists"], true) << unsafe.output;
  const CommandRun found = run_riskstar("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.5 --json");
  ASSERT_EQ(found.status, 0) << found.output;
  EXPECT_FALSE(nlohmann::json::parse(found.output).contains("route_exists")) << found.output;
}

TEST(Cli, PlanReportsNoPathAndWritesSvg) {
  const auto map = temp_file("example2.txt", kExample);
  const auto svg = (std::filesystem::path(map).parent_path() / "plan.svg").string();
  const CommandRun run = run_riskstar("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.95 --svg " + svg);
  ASSERT_EQ(run.status, 0) << run.output;
  EXPECT_NE(run.output.find("no feasible path"), std::string::npos) << run.output;
  std::ifstream in(svg);
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  EXPECT_NE(text.find("<svg"), std::string::npos);
  EXPECT_NE(text.find("fill=\"blue\""), std::string::npos) << "expansion counts are drawn";
}

// render draws a map alone, or a path as solve writes it (its ends marked as start and goal);
// a path that leaves the grid, crosses a building or jumps is refused with the cell it names.
TEST(Cli, RenderDrawsAMapAndASolvedPath) {
  const auto map = temp_file("render.txt", kExample);
  const auto folder = std::filesystem::path(map).parent_path();
  const auto read = [](const std::string& path) {
    std::ifstream in(path);
    return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  };
  const auto count = [](const std::string& text, const std::string& what) {
    std::size_t n = 0;
    for (auto at = text.find(what); at != std::string::npos; at = text.find(what, at + 1)) ++n;
    return n;
  };
  const std::string bare = (folder / "render-bare.svg").string();
  CommandRun run = run_riskstar("render --map " + map + " --out " + bare);
  ASSERT_EQ(run.status, 0) << run.output;
  EXPECT_EQ(count(read(bare), "<rect"), 4u) << "one per cell, nothing marked";
  const std::string drawn = (folder / "render-path.svg").string();
  run = run_riskstar("render --map " + map + " --path '0:0;1:0;1:1' --out " + drawn);
  ASSERT_EQ(run.status, 0) << run.output;
  EXPECT_NE(run.output.find("a path of 2 moves"), std::string::npos) << run.output;
  const std::string text = read(drawn);
  EXPECT_EQ(count(text, "stroke=\"red\""), 3u);
  EXPECT_EQ(count(text, "stroke=\"yellow\""), 1u);
  EXPECT_EQ(count(text, "stroke=\"limegreen\""), 1u);
  const std::string out = " --out " + (folder / "render-bad.svg").string();
  expect_error("render --map " + map + " --path '0:0;1:1'" + out,
               {map + ": --path cell 1 (1, 1) is not one move from (0, 0); a path steps to a 4-neighbour"});
  expect_error("render --map " + map + " --path '0:0;0:5'" + out, {"--path cell 1 (0, 5)", "off the 2 x 2 grid"});
  expect_error("render --map " + map + " --path '0,0'" + out, {"--path cell 0 '0,0' is not X:Y"});
  const auto walled = temp_file("render-walled.txt", "0 1\n0 0\n");
  expect_error("render --map " + walled + " --path '0:0;0:1'" + out, {"--path cell 1 (0, 1)", "building"});
  expect_error("render --map " + map + " --out /nonexistent-riskstar-folder/r.svg", {"does not exist"});
}

TEST(Cli, SolveWritesOneRowPerQuery) {
  const auto map = temp_file("example3.txt", kExample);
  const auto queries = temp_file("queries.csv", "map,sx,sy,gx,gy,min_safety,note\n0,0,0,1,1,0.9,a\n0,0,0,1,1,0.95,b\n");
  const auto out = (std::filesystem::path(map).parent_path() / "out.csv").string();
  const CommandRun run = run_riskstar("solve --maps " + map + " --queries " + queries + " --out " + out + " --threads 2");
  ASSERT_EQ(run.status, 0) << run.output;
  const std::vector<std::string> rows = lines_of(out, 3);
  const std::string& header = rows[0];
  const std::string& first = rows[1];
  const std::string& second = rows[2];
  EXPECT_EQ(header, "map,sx,sy,gx,gy,min_safety,found,moves,safety,expanded,generated,heuristic_us,search_us,path");
  EXPECT_EQ(first.substr(0, 24), "0,0,0,1,1,0.9,true,2,0.9");
  EXPECT_EQ(first.substr(first.rfind(',') + 1), "0:0;1:0;1:1");
  EXPECT_EQ(second.substr(0, 21), "0,0,0,1,1,0.95,false,");

  // Threshold and safety in full: to 9 and 12 digits a path that meets its threshold exactly
  // printed 0.333333333 and 0.333333333333, below the query's 0.33333333333333337.
  const auto exact_map = temp_file("exact.txt", "0 0.6666666666666666\n");
  const auto exact_queries = temp_file("exact.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,0,1,0.33333333333333337\n");
  ASSERT_EQ(0, run_riskstar("solve --maps " + exact_map + " --queries " + exact_queries + " --out " + out).status);
  const std::string exact_row = lines_of(out, 2)[1];
  const std::string expected = "0,0,0,0,1,0.33333333333333337,true,1,0.33333333333333337,";
  EXPECT_EQ(exact_row.substr(0, expected.size()), expected);
}

TEST(Cli, SolveReadsSpreadsheetCsv) {
  // A spreadsheet's export: byte-order mark, quoted names and values, "" inside a quoted field,
  // CRLF line ends.
  const auto map = temp_file("sheet.txt", kExample);
  const auto queries = temp_file("sheet.csv",
                                 "\xEF\xBB\xBF\"map\",\"sx\",sy,\"gx\",gy,\"min_safety\",\"note\"\r\n"
                                 "0,\"0\",0, \"1\" ,1,\"0.9\",\"say \"\"hi\"\", then go\"\r\n");
  const auto out = (std::filesystem::path(map).parent_path() / "sheet-out.csv").string();
  const CommandRun run = run_riskstar("solve --maps " + map + " --queries " + queries + " --out " + out);
  ASSERT_EQ(run.status, 0) << run.output;
  EXPECT_EQ(lines_of(out, 2)[1].substr(0, 24), "0,0,0,1,1,0.9,true,2,0.9");
}

// Lines that end in a lone \r (the classic Mac line end) read as one line: a header and no
// queries, status 0 (or a header naming '0' twice). They end lines now, as \n and \r\n do.
TEST(Cli, SolveReadsClassicMacLineEnds) {
  const auto map = temp_file("mac.txt", kExample);
  const auto out = (std::filesystem::path(map).parent_path() / "mac-out.csv").string();
  const auto one = temp_file("mac-one.csv", "map,sx,sy,gx,gy,min_safety,note\r1,2,3,4,5,0.8,x\r");
  expect_error("solve --maps " + map + " --queries " + one + " --out " + out,
               {"mac-one.csv: line 2, column 'map': map 1 is not in"});
  const auto two = temp_file("mac.csv", "map,sx,sy,gx,gy,min_safety\r0,0,0,1,1,0.9\r\r0,0,0,1,1,0.95");
  const CommandRun run = run_riskstar("solve --maps " + map + " --queries " + two + " --out " + out);
  ASSERT_EQ(run.status, 0) << run.output;
  const std::vector<std::string> rows = lines_of(out, 3);
  const std::string& first = rows[1];
  const std::string& second = rows[2];
  EXPECT_EQ(first.substr(0, 19), "0,0,0,1,1,0.9,true,");
  EXPECT_EQ(second.substr(0, 21), "0,0,0,1,1,0.95,false,");
}

TEST(CliErrors, UnknownCommandNamesTheCommands) {
  expect_error("plna --map x", {"unknown command 'plna'", "plan", "render", "solve"});
  const CommandRun version = run_riskstar("--version");
  EXPECT_EQ(version.status, 0) << version.output;
  EXPECT_EQ(version.output.rfind("riskstar ", 0), 0u) << version.output;
}

TEST(CliErrors, MalformedMap) {
  const auto map = temp_file("ragged.txt", "0 0 0\n0 0\n");
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9", {"ragged.txt", "line 2"});
  const auto npy = temp_file("garbage.npy", "garbage");
  expect_error("plan --map " + npy + " --start 0,0 --goal 1,1 --min-safety 0.9", {"garbage.npy", "bad magic"});
}

// A version-1 float32 .npy whose header claims `shape` (any text), followed by `payload` zero bytes.
std::string npy_with_shape(const std::string& shape, std::size_t payload) {
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': " + shape + ", }";
  header.resize(118, ' ');
  header += '\n';
  std::string npy = "\x93NUMPY";
  npy += '\x01';
  npy += '\x00';
  npy += static_cast<char>(header.size() & 0xff);
  npy += static_cast<char>(header.size() >> 8);
  return npy + header + std::string(payload, '\0');
}

// Bytes quoted from a damaged file come out escaped (\xNN), so the message stays one printable
// line of well-formed UTF-8.
TEST(CliErrors, DamagedHeaderBytesAreEscaped) {
  const auto map = temp_file("damaged.npy", npy_with_shape("(\xad" "2, 2)", 16));
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9",
               {"damaged.npy", "\\xad2"});
  EXPECT_EQ(run_riskstar("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9").output.find('\xad'),
            std::string::npos);
}

// A folder where a file belongs (it opens on Linux, then fails on the first read).
TEST(CliErrors, FolderInsteadOfAFile) {
  const auto folder = std::filesystem::path(temp_file("placeholder.txt", "0")).parent_path() / "maps.npy";
  std::filesystem::create_directories(folder);
  expect_error("plan --map " + folder.string() + " --start 0,0 --goal 1,1 --min-safety 0.9",
               {"maps.npy", "is a folder, not a file"});
  const auto map = temp_file("folder-test.txt", kExample);
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --heuristic learned --weights " +
                   folder.parent_path().string(),
               {folder.parent_path().string(), "is a folder, not a file"});
}

// Shapes past what the planner takes: a damaged header's shape whose product overflows (it read
// as a 0 x 0 grid), and maps or stacks past kMaxMapCells / kMaxStackCells (bad_alloc before).
TEST(CliErrors, MapsPastTheSizeLimit) {
  const auto map = temp_file("huge-shape.npy", npy_with_shape("(4294967296, 4294967296)", 64));
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9",
               {"huge-shape.npy", "(4294967296, 4294967296)", "too large"});
  const auto out = (std::filesystem::path(map).parent_path() / "generated.npy").string();
  expect_error("generate random --size 5000,5000 --out " + out, {"5000 x 5000", "16777216 cells"});
  expect_error("generate random --count 2000000 --out " + out, {"2000000 maps of 16 x 16", "268435456"});
  expect_error("wind --random-city 1 --size 2000,2000 --speed 5 --height 30 --out " + out,
               {"2000 x 2000", "lattice nodes", "--nodes-per-cell"});
}

// generate random's refusals name the option typed and what it takes; a --buildings left out is
// never blamed for what --free and --risky leave.
TEST(CliErrors, GenerateRandomNamesTheOption) {
  const auto folder = std::filesystem::path(temp_file("generate-named.txt", "")).parent_path();
  const std::string out = " --out " + (folder / "named.npy").string();
  expect_error("generate random --size 4,4 --free nan" + out,
               {"--free NaN is outside [0, 1]; give the share of free cells, such as 0.5"});
  expect_error("generate random --size 4,4 --risky 2" + out, {"--risky 2 is outside [0, 1]; give the share of risky cells"});
  expect_error("generate random --size 4,4 --free 0.5 --buildings -0.5" + out,
               {"--buildings -0.5 is outside [0, 1]; give the share of building cells"});
  expect_error("generate random --size 4,4 --free 0.9 --risky 0.3" + out,
               {"sum to 1.2", "adjust --free, --risky or --buildings"});
  expect_error("generate random --size 4,4 --max-risk nan" + out, {"--max-risk NaN is outside [0, 1)", "such as 0.01"});
  for (const std::string count : {"-1", "0"}) {
    expect_error("generate random --size 4,4 --count " + count + out,
                 {"--count " + count + " is below 1; give the number of maps to write, such as --count 10"});
  }
  EXPECT_FALSE(std::filesystem::exists(folder / "named.npy"));
}

// eval's and dataset's case filter names the option that is out of range and what it takes.
TEST(CliErrors, CaseFilterNamesTheOption) {
  const std::string maps = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/random.npy";
  const auto folder = std::filesystem::path(temp_file("filter-named.txt", "")).parent_path();
  const std::string eval = "eval --maps " + maps + " --min-safety 0.9 --heuristics manhattan";
  const std::string dataset = "dataset --maps " + maps + " --target oracle --out " + (folder / "filter-ds").string();
  for (const std::string& command : {eval, dataset}) {
    expect_error(command + " --max-endpoint-risk 2",
                 {"--max-endpoint-risk 2 is outside [0, 1]; give the highest risk a start or goal may have, "
                  "such as 0.1 (the default)"});
    expect_error(command + " --min-manhattan -1", {"--min-manhattan -1 is negative; give a distance of 0 or more"});
    expect_error(command + " --min-moves -3", {"--min-moves -3 is negative; give a number of moves of 0 or more"});
  }
  expect_error(dataset + " --initial-safety 1.5", {"--initial-safety 1.5 is outside (0, 1]; give the start's safety"});
}

TEST(CliErrors, ValueOutsideUnitInterval) {
  const auto map = temp_file("high.txt", "0 0\n0 1.5\n");
  expect_error("plan --map " + map + " --start 0,0 --goal 1,0 --min-safety 0.9",
               {"high.txt", "1.5 at (1, 1)", "outside [0, 1]"});
}

TEST(CliErrors, NanInMap) {
  const auto map = temp_file("nan.txt", "0 nan\n0 0\n");
  expect_error("plan --map " + map + " --start 0,0 --goal 1,0 --min-safety 0.9", {"nan.txt", "NaN at (0, 1)"});
}

TEST(CliErrors, StartOrGoalOffTheGrid) {
  const auto map = temp_file("off.txt", kExample);
  expect_error("plan --map " + map + " --start 2,0 --goal 1,1 --min-safety 0.9",
               {"off.txt: start (2, 0) is off the 2 x 2 grid"});
  expect_error("render --map " + map + " --path '0:0;0:2' --out " + map + ".svg",
               {"off.txt: --path cell 1 (0, 2) is off the 2 x 2 grid"});
  expect_error("plan --map " + map + " --start 4294967296,0 --goal 1,1 --min-safety 0.9",
               {"start (4294967296, 0) is off the 2 x 2 grid"});
  expect_error("plan --map " + map + " --start 0,0 --goal 0,-1 --min-safety 0.9", {"goal (0, -1) is off"});
  expect_error("plan --map " + map + " --start zero --goal 1,1 --min-safety 0.9", {"is not X,Y"});
  expect_error("plan --map " + map + " --start ' , ' --goal 1,1 --min-safety 0.9", {"is not X,Y"});
  EXPECT_EQ(0, run_riskstar("plan --map " + map + " --start ' 0 , 0 ' --goal '1,1 ' --min-safety 0.9").status);
}

TEST(CliErrors, StartOrGoalOnABuilding) {
  const auto map = temp_file("building.txt", "0 1\n0 0\n");
  expect_error("plan --map " + map + " --start 0,1 --goal 1,1 --min-safety 0.9",
               {"building.txt", "start (0, 1) is on a building"});
  expect_error("plan --map " + map + " --start 0,0 --goal 0,1 --min-safety 0.9", {"goal (0, 1) is on a building"});
}

TEST(CliErrors, ThresholdOutsideUnitInterval) {
  const auto map = temp_file("eps.txt", kExample);
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0", {"outside (0, 1]"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 1.2", {"outside (0, 1]"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety nan", {"--min-safety"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --initial-safety 2",
               {"initial safety", "outside (0, 1]"});
  // At 0 no path clears any threshold: refused rather than answered "no path" every time.
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --initial-safety 0",
               {"eps.txt", "initial safety 0 is outside (0, 1]"});
  // The value as given, not rounded to 6 digits (which printed "1 is outside (0, 1]").
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 1.0000001",
               {"minimal safety 1.0000001 is outside (0, 1]"});
  expect_error("eval --maps " + map + " --min-safety 1.5 --heuristics bfs",
               {"minimal safety 1.5 is outside (0, 1]"});
  expect_error("eval --maps " + map + " --min-safety 0 --heuristics bfs", {"minimal safety 0 is outside (0, 1]"});
  // dataset takes its default from a wind* or random* file name only when --min-safety is absent:
  // a given 0, negative or NaN threshold once fell back to that default without a word.
  const auto wind = temp_file("wind-eps.txt", kExample);
  const std::string dataset = "dataset --maps " + wind + " --quiet --out " +
                              (std::filesystem::path(wind).parent_path() / "ds-eps").string();
  expect_error(dataset + " --min-safety 0", {"minimal safety 0 is outside (0, 1]"});
  expect_error(dataset + " --min-safety -0.5", {"minimal safety -0.5 is outside (0, 1]"});
  expect_error(dataset + " --min-safety nan", {"minimal safety NaN is outside (0, 1]"});
}

TEST(CliErrors, BadQueriesFileNamesTheLine) {
  const auto map = temp_file("q.txt", kExample);
  const auto out = (std::filesystem::path(map).parent_path() / "q-out.csv").string();
  const auto no_header = temp_file("noheader.csv", "0,0,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + no_header + " --out " + out, {"noheader.csv", "header"});
  const auto bad_eps = temp_file("badeps.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9\n0,0,0,1,1,1.5\n");
  expect_error("solve --maps " + map + " --queries " + bad_eps + " --out " + out, {"badeps.csv: line 3", "outside (0, 1]"});
  const auto bad_map = temp_file("badmap.csv", "map,sx,sy,gx,gy,min_safety\n3,0,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + bad_map + " --out " + out, {"line 2", "map 3 is not in"});
  const auto word = temp_file("word.csv", "map,sx,sy,gx,gy,min_safety\n0,a,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + word + " --out " + out, {"line 2, column 'sx'", "not an integer"});
  const auto unclosed = temp_file("unclosed.csv", "map,sx,sy,gx,gy,min_safety\n0,\"0,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + unclosed + " --out " + out,
               {"unclosed.csv: line 2", "quote opened at character 3 is never closed"});
  const auto after_quote = temp_file("afterquote.csv", "\"map\"x,sx,sy,gx,gy,min_safety\n");
  expect_error("solve --maps " + map + " --queries " + after_quote + " --out " + out,
               {"afterquote.csv: line 1", "text after the closing quote"});
  const auto huge = temp_file("huge.csv", "map,sx,sy,gx,gy,min_safety\n0,4294967296,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + huge + " --out " + out,
               {"line 2, column 'sx'", "too large"});
  const auto building = temp_file("bq.txt", "0 1\n0 0\n");
  const auto on_building = temp_file("onb.csv", "map,sx,sy,gx,gy,min_safety\n0,0,1,1,1,0.9\n");
  expect_error("solve --maps " + building + " --queries " + on_building + " --out " + out,
               {"onb.csv: line 2", "on a building"});
}

// solve's messages about a query said what was wrong but not what to do, and a threshold out of
// range was told to "pass a threshold such as --min-safety 0.9", an option solve does not have
// (its thresholds are a column); 1e-400 was quoted as 0.
TEST(CliErrors, SolveMessagesSayWhatToDoInTheCsv) {
  const auto map = temp_file("todo.txt", kExample);
  const auto out = (std::filesystem::path(map).parent_path() / "todo-out.csv").string();
  const std::string solve = "solve --maps " + map + " --out " + out + " --queries ";
  const std::string header = "map,sx,sy,gx,gy,min_safety,initial_safety\n";
  const std::pair<std::string, std::string> cases[] = {
      {"0,0,0,1,1,1.5,1", "line 2, column 'min_safety': 1.5 is outside (0, 1]; give the least safety a path may keep, such as 0.9"},
      {"0,0,0,1,1,1e-400,1", "column 'min_safety': 1e-400 is outside (0, 1]"},
      {"0,0,0,1,1,0.9,0", "column 'initial_safety': 0 is outside (0, 1]; give the safety at the start"},
      {"0,0,0,1,1,0.9", "column 'initial_safety': missing value; give every row a value in each column"},
      {"0,0,x,1,1,0.9,1", "column 'sy': 'x' is not an integer; give a whole number"},
      {"0,0,0,1,1,high,1", "column 'min_safety': 'high' is not a number; give the least safety"},
      {"0,0,0,2,1,0.9,1", "line 2: goal (2, 1) is off the 2 x 2 grid; use 0 <= x < 2 and 0 <= y < 2"},
      {"1,0,0,1,1,0.9,1", "map 1 is not in " + map + " (it holds 1 maps: use 0..0)"},
  };
  for (const auto& [row, expected] : cases) {
    const CommandRun run = run_riskstar(solve + temp_file("todo.csv", header + row + "\n"));
    EXPECT_EQ(run.status, 2) << row;
    EXPECT_NE(run.output.find(expected), std::string::npos) << row << "\n" << run.output;
    EXPECT_EQ(run.output.find("--min-safety"), std::string::npos) << row << "\n" << run.output;
  }
}

// A UTF-16 file (PowerShell's > writes one) read as bytes: "header has no 'map' column", of a
// header that shows map,sx,... in any editor.
TEST(CliErrors, SolveNamesAUtf16QueriesFile) {
  const auto map = temp_file("utf16.txt", kExample);
  const auto out = (std::filesystem::path(map).parent_path() / "utf16-out.csv").string();
  std::string utf16 = "\xFF\xFE";
  for (const char c : std::string("map,sx,sy,gx,gy,min_safety\r\n0,0,0,1,1,0.9\r\n")) utf16 += std::string{c, '\0'};
  expect_error("solve --maps " + map + " --out " + out + " --queries " + temp_file("utf16.csv", utf16),
               {"utf16.csv: is UTF-16 text", "save it as UTF-8"});
}

// Text maps and layouts saved as UTF-16 (either byte order) say so and how to save them as UTF-8,
// as solve's queries do: they read as "'\xff\xfe0\x00' is not a number".
TEST(CliErrors, Utf16MapsAndLayoutsSaySaveAsUtf8) {
  const auto utf16 = [](const std::string& text, bool big_endian) {
    std::string out = big_endian ? "\xFE\xFF" : "\xFF\xFE";
    for (const char c : text) out += big_endian ? std::string{'\0', c} : std::string{c, '\0'};
    return out;
  };
  const std::string save = "is UTF-16 text (it starts with a UTF-16 byte-order mark); save it as UTF-8 "
                           "(Out-File -Encoding utf8, or Notepad's Save As with Encoding UTF-8)";
  const auto out = std::filesystem::path(temp_file("utf16-dummy.txt", "")).parent_path();
  for (const bool big_endian : {false, true}) {
    const auto map = temp_file("utf16-map.txt", utf16(kExample, big_endian));
    expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.5", {map + ": " + save});
    const auto layout = temp_file("utf16-city.txt", utf16("0 0 0\r\n0 10 0\r\n0 0 0\r\n", big_endian));
    expect_error("wind --layout " + layout + " --speed 5 --height 10 --out " + (out / "utf16-wind.npy").string(),
                 {layout + ": " + save});
  }
}

// A row with more fields than the header (a trailing comma makes one), a column named twice and a
// byte 0 inside a number were read without a word; an --out that is the queries file overwrote it.
TEST(CliErrors, SolveRefusesLooseCsv) {
  const auto map = temp_file("loose.txt", kExample);
  const auto out = (std::filesystem::path(map).parent_path() / "loose-out.csv").string();
  const std::string solve = "solve --maps " + map + " --out " + out + " --queries ";
  expect_error(solve + temp_file("extra.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9,7\n"),
               {"extra.csv: line 2 has 7 fields but the header names 6 columns"});
  expect_error(solve + temp_file("trailing.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9,\n"),
               {"trailing.csv: line 2 has 7 fields"});
  expect_error(solve + temp_file("twice.csv", "map,sx,sy,gx,gy,min_safety,map\n0,0,0,1,1,0.9,0\n"),
               {"twice.csv: line 1", "names 'map' twice (columns 1 and 7)"});
  std::string nul_row = "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9";
  nul_row += '\0';
  nul_row += "\n";
  expect_error(solve + temp_file("nul.csv", nul_row), {"nul.csv: line 2, column 'min_safety'", "not a number"});
  const auto queries = temp_file("self.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + queries + " --out " + queries,
               {"self.csv: is also the input", "name another output"});
  EXPECT_EQ("map,sx,sy,gx,gy,min_safety", first_line_of(queries)) << "the queries file was overwritten";
  // Extra named columns stay allowed (and ignored).
  const auto named = temp_file("named.csv", "map,sx,sy,gx,gy,min_safety,note\n0,0,0,1,1,0.9,x\n");
  EXPECT_EQ(0, run_riskstar(solve + named).status);
}

// CLI11 reads an empty value as 0 for a number and as "not given" for a file name: --initial-safety
// '' planned at safety 0 and --svg '' wrote nothing, both with status 0.
TEST(CliErrors, EmptyValuesAreRefused) {
  const auto map = temp_file("empty.txt", kExample);
  const std::string plan = "plan --map " + map + " --start 0,0 --goal 1,1";
  expect_error(plan + " --min-safety 0.9 --initial-safety ''",
               {"--initial-safety was given an empty value"});
  expect_error(plan + " --min-safety=", {"--min-safety was given an empty value"});
  expect_error(plan + " --min-safety 0.9 --svg ''", {"--svg was given an empty value"});
  expect_error(plan + " --min-safety 0.9 --label-budget ''", {"--label-budget was given an empty value"});
  expect_error("plan --map '' --start 0,0 --goal 1,1 --min-safety 0.9", {"--map was given an empty value"});
  EXPECT_EQ(0, run_riskstar(plan + " --min-safety 0.9").status);
}

// CLI11's own refusals are one line with where to look, like the commands' errors.
TEST(CliErrors, OptionParseErrorsAreOneLine) {
  const auto map = temp_file("parse.txt", kExample);
  const std::string plan = "plan --map " + map + " --start 0,0 --goal 1,1";
  for (const std::string& tail : {std::string(" --min-safety abc"), std::string(" --min-safety 0.9 --bogus"),
                                  std::string("")}) {
    const CommandRun run = run_riskstar(plan + tail);
    EXPECT_GE(run.status, 100) << tail << ": " << run.output;
    EXPECT_EQ(1, std::count(run.output.begin(), run.output.end(), '\n')) << tail << ": " << run.output;
    EXPECT_NE(run.output.find("riskstar plan --help"), std::string::npos) << run.output;
  }
  expect_error(plan + " --min-safety 0.9 --label-budget 99999999999999999999",
               {"--label-budget 99999999999999999999 is past 9223372036854775807"});
}

// The out-of-memory line names what bounds memory in that command: plan and solve have no --cases,
// their search's labels are capped by --label-budget.
TEST(CliErrors, OutOfMemoryHintFitsTheCommand) {
  for (const std::string command : {"plan", "solve"}) {
    const std::string message = riskstar::out_of_memory_message(command);
    EXPECT_NE(message.find("--label-budget N"), std::string::npos) << message;
    EXPECT_EQ(message.find("--cases"), std::string::npos) << message;
  }
  EXPECT_NE(riskstar::out_of_memory_message("plan").find("higher --min-safety"), std::string::npos);
  EXPECT_NE(riskstar::out_of_memory_message("solve").find("min_safety values in the queries"), std::string::npos);
  for (const std::string command : {"eval", "dataset"}) {
    const std::string message = riskstar::out_of_memory_message(command);
    EXPECT_NE(message.find("--cases N samples them in bounded memory"), std::string::npos) << message;
    EXPECT_EQ(message.find("--label-budget"), std::string::npos) << message;
  }
  const std::string wind = riskstar::out_of_memory_message("wind");
  EXPECT_EQ(wind, "riskstar: out of memory; give this command smaller or fewer maps\n");
}

TEST(CliErrors, UnknownHeuristic) {
  const auto map = temp_file("h.txt", kExample);
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --heuristic astral",
               {"unknown heuristic 'astral'; use zero, manhattan, bfs or learned (with --weights)"});
  // solve takes the same names; a learned-only option beside the typo does not hide it.
  const auto queries = temp_file("h-queries.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + queries + " --heuristic lerned --weights w.safetensors --out " +
                   temp_file("h-out.csv", ""),
               {"unknown heuristic 'lerned'; use zero, manhattan, bfs or learned (with --weights)"});
}

TEST(CliErrors, LearnedOptionsWithoutTheLearnedHeuristic) {
  const auto map = temp_file("lo.txt", kExample);
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --learned-offset 0.5",
               {"--learned-offset is only used with --heuristic learned"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --heuristic learned "
               "--weights w.safetensors --learned-offset 9",
               {"--learned-offset", "9"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --heuristic learned "
               "--weights w.safetensors --learned-offset nan",
               {"--learned-offset nan must be a number of moves in [-8, 8]"});
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --learned-offset 0.5",
               {"--learned-offset is given but --heuristics lists neither learned nor learned+prune"});
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --learned-floor bfs",
               {"--learned-floor is given but --heuristics lists neither learned nor learned+prune"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --learned-floor bfs",
               {"--learned-floor is only used with --heuristic learned"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --heuristic learned "
               "--weights w.safetensors --learned-floor max",
               {"--learned-floor max must be none or bfs"});
}

// Worker and batch counts: a negative or absurd --threads (100,000 threads made the pool abort:
// the system refused a thread while others ran) and a --batch of 0 are refused before any work.
TEST(CliErrors, ThreadAndBatchCountsOutOfRange) {
  const auto map = temp_file("threads.txt", kExample);
  const auto queries = temp_file("threads.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9\n");
  const auto out = (std::filesystem::path(map).parent_path() / "threads-out.csv").string();
  const std::string solve = "solve --maps " + map + " --queries " + queries + " --out " + out;
  expect_error(solve + " --threads 100000", {"--threads", "100000", "0 to 1024"});
  expect_error(solve + " --threads -1", {"--threads", "-1"});
  expect_error(solve + " --batch 0", {"--batch", "0"});
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --threads 5000", {"--threads", "5000"});
  expect_error("wind --count 1 --out " + out + ".npy --threads 5000", {"--threads", "5000"});
  EXPECT_EQ(run_riskstar(solve + " --threads 2").status, 0);
}

// Counts and seeds are unsigned, and CLI11 wraps "-3" to 2^64 - 3: eval and dataset took
// `--cases -3` for every case of the file, and a negative seed ran as one nobody typed.
TEST(CliErrors, NegativeCountsAndSeedsAreRefused) {
  const auto map = temp_file("negative.txt", kExample);
  const auto folder = std::filesystem::path(map).parent_path().string();
  const std::string eval = "eval --maps " + map + " --min-safety 0.9 --heuristics bfs --quiet";
  expect_error(eval + " --cases -3", {"--cases -3 must be a whole number >= 0"});
  expect_error(eval + " --seed -1", {"--seed -1 must be a whole number >= 0"});
  expect_error(eval + " --seed 99999999999999999999", {"--seed 99999999999999999999 is past 2^64 - 1"});
  expect_error("dataset --maps " + map + " --min-safety 0.9 --cases -2 --out " + folder + "/ds-negative",
               {"--cases -2 must be a whole number >= 0"});
  expect_error("generate random --seed -5 --out " + folder + "/negative.npy",
               {"--seed -5 must be a whole number >= 0"});
  expect_error("wind --random-city -2 --size 16,16 --speed 5 --height 30 --out " + folder + "/negative.npy",
               {"--random-city -2 must be a whole number >= 0"});
  const CommandRun largest = run_riskstar("generate random --count 1 --size 4,4 --seed 18446744073709551615 --out " +
                                          folder + "/largest-seed.npy");
  EXPECT_EQ(largest.status, 0) << largest.output;
}

// Output paths are checked before the work (eval wrote its JSON only after every search; wind
// saves after the simulations), and label values must be finite.
TEST(CliErrors, OutputsAndLabelValuesAreCheckedFirst) {
  const auto map = temp_file("outputs.txt", kExample);
  const std::string missing = "/nonexistent-riskstar-folder/out";
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --json " + missing + ".json",
               {missing + ".json", "does not exist"});
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --csv " + missing + ".csv",
               {missing + ".csv", "does not exist"});
  expect_error("wind --random-city 1 --size 16,16 --speed 5 --height 30 --out " + missing + ".npy",
               {missing + ".npy", "does not exist"});
  const auto folder = std::filesystem::path(map).parent_path().string();
  expect_error("generate random --out " + folder, {folder, "is a folder"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --svg " + missing + ".svg",
               {missing + ".svg", "does not exist"});
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics paper-expert --expert-path-value nan",
               {"--expert-path-value nan must be a finite number"});
  expect_error("dataset --maps " + map + " --min-safety 0.9 --path-value inf --out " + folder + "/ds",
               {"--path-value inf must be a finite number"});
  expect_error("dataset --maps " + map + " --min-safety 0.9 --unreachable-cap -5 --out " + folder + "/ds",
               {"--unreachable-cap -5 must be >= 0"});
  // The side outputs of wind were found missing only after the simulation.
  const std::string wind = "wind --random-city 1 --size 8,8 --speed 5 --height 30 --out " + folder + "/w.npy";
  expect_error(wind + " --stats-out " + missing + ".npy", {missing + ".npy", "does not exist"});
  expect_error(wind + " --layouts-out " + missing + ".npy", {missing + ".npy", "does not exist"});
}

// A write that fails only when the file is flushed (a full disk: /dev/full) was reported as
// written by solve and eval, status 0.
TEST(CliErrors, FailedWritesAreReported) {
  if (!std::filesystem::exists("/dev/full")) GTEST_SKIP() << "skipped: no /dev/full on this system";
  const auto map = temp_file("full.txt", kExample);
  const auto queries = temp_file("full.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + queries + " --out /dev/full",
               {"/dev/full: write failed"});
  const std::string eval = "eval --maps " + std::string(RISKSTAR_TEST_DATA) +
                           "/seed-maps/wind.npy --cases 5 --min-safety 0.8 --heuristics bfs --quiet";
  for (const std::string& report : {std::string(" --json"), std::string(" --csv")}) {
    const CommandRun run = run_riskstar(eval + report + " /dev/full");  // after the table on stdout
    EXPECT_EQ(2, run.status) << report << ": " << run.output;
    EXPECT_NE(run.output.find("riskstar: /dev/full: write failed"), std::string::npos) << run.output;
  }
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --svg /dev/full",
               {"/dev/full: write failed"});
  expect_error("generate random --size 2,2 --count 1 --out /dev/full", {"/dev/full: write failed"});
}

// An output naming an input (or another output) destroyed it: eval --json over the maps, render
// over its map, dataset over the maps.npy it reads, two wind outputs in one file.
TEST(CliErrors, OutputsNeverOverwriteInputs) {
  const auto map = temp_file("overwrite.txt", kExample);
  const auto folder = std::filesystem::path(map).parent_path();
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --json " + map,
               {"overwrite.txt: is also the input"});
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --json " + (folder / "r").string() +
                   " --csv " + (folder / "." / "r").string(),
               {"is also the --json output"});
  expect_error("render --map " + map + " --out " + map, {"is also the input"});
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --svg " + map, {"is also the input"});
  const auto dataset_dir = folder / "ds-self";
  std::filesystem::create_directories(dataset_dir);
  std::filesystem::copy_file(map, dataset_dir / "maps.npy", std::filesystem::copy_options::overwrite_existing);
  expect_error("dataset --maps " + (dataset_dir / "maps.npy").string() + " --min-safety 0.9 --quiet --out " +
                   dataset_dir.string(),
               {"maps.npy: is also the input"});
  const std::string w = (folder / "w-self.npy").string();
  expect_error("wind --random-city 1 --size 8,8 --speed 5 --height 30 --out " + w + " --stats-out " + w,
               {"is also the --out output"});
  // Two spellings of one file that does not exist yet (relative, through "./").
  const CommandRun spelled = run_riskstar("wind --random-city 1 --size 8,8 --speed 5 --height 30 --quiet "
                                          "--out w-new.npy --layouts-out ./w-new.npy");
  EXPECT_EQ(2, spelled.status) << spelled.output;
  EXPECT_NE(spelled.output.find("is also the --out output"), std::string::npos) << spelled.output;
  std::filesystem::remove("w-new.npy");
  // eval's split file is an input too.
  const auto stack = folder / "split-self.txt";
  std::filesystem::copy_file(map, stack, std::filesystem::copy_options::overwrite_existing);
  std::ofstream(folder / "split-self.txt-split.txt") << "test\n";
  expect_error("eval --maps " + stack.string() + " --split test --min-safety 0.9 --heuristics bfs --csv " +
                   (folder / "split-self.txt-split.txt").string(),
               {"is also the split file"});
  EXPECT_EQ("0 0.1", first_line_of(map)) << "the map was overwritten";
}

// infer wrote its outputs over whichever input --out named: the maps, the cases or the weights.
TEST(CliErrors, InferNeverOverwritesItsInputs) {
  const auto maps = temp_file("infer-maps.txt", kExample);
  const auto cases = temp_file("infer-cases.npy", "cases");
  const auto weights = temp_file("infer-weights.safetensors", "weights");
  const std::string infer = "infer --weights " + weights + " --maps " + maps + " --cases " + cases + " --out ";
  expect_error(infer + maps, {"infer-maps.txt: is also the input"});
  expect_error(infer + cases, {"infer-cases.npy: is also the input"});
  expect_error(infer + weights, {"infer-weights.safetensors: is also the input"});
  EXPECT_EQ("0 0.1", first_line_of(maps)) << "the maps were overwritten";
}

// plan --svg, eval --json or --csv and solve --out naming the model wrote the report over the weights.
TEST(CliErrors, ReportsNeverOverwriteTheWeights) {
  const auto map = temp_file("report-weights.txt", kExample);
  const auto weights = temp_file("report-weights.safetensors", "weights");
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --heuristic learned --weights " +
                   weights + " --svg " + weights,
               {"report-weights.safetensors: is also the --weights model"});
  const std::string eval =
      "eval --maps " + map + " --min-safety 0.9 --heuristics learned --quiet --weights " + weights;
  expect_error(eval + " --json " + weights, {"report-weights.safetensors: is also the --weights model"});
  expect_error(eval + " --csv " + weights, {"report-weights.safetensors: is also the --weights model"});
  const auto queries = temp_file("report-weights.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9\n");
  expect_error("solve --maps " + map + " --queries " + queries + " --heuristic learned --weights " + weights +
                   " --out " + weights,
               {"report-weights.safetensors: is also the --weights model"});
  EXPECT_EQ("weights", first_line_of(weights)) << "the weights were overwritten";
}

#if defined(RISKSTAR_HAVE_CUDA)
// A CUDA build opens cuBLASLt only when it builds a CUDA model: linked, the 540 MB library was
// mapped at every start, 70 ms and 210 MB of resident memory for a command as small as --version.
// The loader's own trace (LD_DEBUG=libs) lists what a command loads.
TEST(Cli, CommandsWithoutACudaModelNeverLoadCublasLt) {
  const auto map = temp_file("no-cublaslt.txt", kExample);
  for (const std::string& arguments :
       {std::string("--version"), "plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9"}) {
    const std::string command =
        "env -u LD_DEBUG_OUTPUT LD_DEBUG=libs " + std::string(RISKSTAR_BINARY) + " " + arguments + " 2>&1";
    FILE* pipe = popen(command.c_str(), "r");
    ASSERT_NE(pipe, nullptr);
    std::string trace;
    std::array<char, 4096> buffer{};
    while (std::fgets(buffer.data(), buffer.size(), pipe)) trace += buffer.data();
    EXPECT_EQ(pclose(pipe), 0) << trace;
    // The linked CUDA runtime shows that the trace is there at all.
    EXPECT_NE(trace.find("libcudart"), std::string::npos) << arguments << ": no loader trace\n" << trace;
    EXPECT_EQ(trace.find("libcublasLt"), std::string::npos) << arguments << " loaded cuBLASLt";
  }
}
#endif

// Standard output to a full disk exited 0; --device went unused with an exact heuristic; step
// counts past int wrapped round (wind --spinup-passes 1e7 ran as 0); float options past float32.
TEST(CliErrors, MoreSilentPassesFromTheSecondFuzzRound) {
  const auto map = temp_file("round2.txt", kExample);
  const std::string plan = "plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9";
  if (std::filesystem::exists("/dev/full")) {
    // stdout to the full device, stderr to a file (run_riskstar sends both to its pipe).
    const auto errors = std::filesystem::path(map).parent_path() / "full-stderr.txt";
    const int raw = std::system((std::string(RISKSTAR_BINARY) + " " + plan + " > /dev/full 2> " +
                                 errors.string()).c_str());
    EXPECT_TRUE(WIFEXITED(raw) && WEXITSTATUS(raw) == 2) << raw;
    std::ifstream in(errors);
    const std::string message((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    EXPECT_NE(message.find("writing to standard output failed"), std::string::npos) << message;
  }
  expect_error(plan + " --device cuda", {"--device is only used with --heuristic learned"});
  // eval ran its exact heuristics and took --device cuda without a word.
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --device cuda",
               {"--device is given but --heuristics lists neither learned nor learned+prune"});
  // An endless input is read up to its limit and refused (it grew until memory ran out).
  expect_error("plan --map /dev/zero --start 0,0 --goal 1,1 --min-safety 0.9",
               {"/dev/zero: at least", "more than the 1073741824 this input may hold"});
  const std::string wind = "wind --random-city 1 --size 8,8 --speed 5 --height 30 --quiet --out " +
                           (std::filesystem::path(map).parent_path() / "steps.npy").string();
  expect_error(wind + " --spinup-passes 1e7", {"--spinup-passes 1e+07", "more than 2^31 - 1"});
  expect_error(wind + " --averaging-passes inf", {"--averaging-passes inf"});
  expect_error(wind + " --lattice-speed 1e-9", {"lattice steps, more than 2^31 - 1"});
  const std::string dataset = "dataset --maps " + map + " --min-safety 0.9 --quiet --out " +
                              (std::filesystem::path(map).parent_path() / "ds-r2").string();
  expect_error(dataset + " --unreachable-cap 1e39", {"--unreachable-cap 1e39 must be a finite number"});
  expect_error(dataset + " --target paper --path-value -1", {"--path-value -1 must be >= 0"});
}

// Layout scales and the flow direction: a negative or NaN --pgm-scale made every roof ground, and
// --direction 1e30 ran.
TEST(CliErrors, WindLayoutScalesAndDirection) {
  const auto layout = temp_file("scale.pgm", "P2\n4 4\n255\n0 0 0 0\n0 90 90 0\n0 90 90 0\n0 0 0 0\n");
  const auto out = (std::filesystem::path(layout).parent_path() / "scale-out.npy").string();
  const std::string wind = "wind --layout " + layout + " --speed 5 --height 30 --out " + out;
  expect_error(wind + " --pgm-scale -1", {"--pgm-scale -1 must be a height in metres per gray level > 0"});
  expect_error(wind + " --pgm-scale nan", {"--pgm-scale NaN"});
  expect_error(wind + " --tree-height -1", {"--tree-height -1 must be a height in metres >= 0"});
  expect_error(wind + " --direction 1e30", {"--direction must be an angle in [-360, 360] degrees"});
  expect_error(wind + " --direction nan", {"--direction must be an angle"});
  // Checked even where no layout file uses them, and the lattice options name themselves.
  const std::string city = "wind --random-city 1 --size 8,8 --speed 5 --height 30 --out " + out;
  expect_error(city + " --pgm-scale -1", {"--pgm-scale -1"});
  expect_error(city + " --cell-reynolds inf", {"--cell-reynolds inf must be finite"});
  expect_error(city + " --reference-height nan", {"--reference-height NaN must be a height"});
  // A MovingAI map with more rows than its header's height: the extra rows were dropped.
  const auto tall = temp_file("tall.map", "type octile\nheight 2\nwidth 3\nmap\n...\n.@.\n...\n");
  expect_error("wind --layout " + tall + " --speed 5 --height 30 --out " + out,
               {"tall.map: line 7 is a map row past the 2"});
  const auto untyped = temp_file("untyped.map", "height 2\nwidth 3\nmap\n...\n...\n");
  expect_error("wind --layout " + untyped + " --speed 5 --height 30 --out " + out,
               {"untyped.map: a MovingAI map starts with its 'type octile' line"});
  const auto junk = temp_file("junk.pgm", "P2\n2 2\n255\n0 1\nx 3\n");
  expect_error("wind --layout " + junk + " --speed 5 --height 30 --out " + out,
               {"junk.pgm: PGM value 2 (row 1, column 0) is 'x'"});
}

TEST(CliErrors, PrecisionIsForTheLearnedHeuristicOnCuda) {
  const auto map = temp_file("pr.txt", kExample);
  const std::string weights = std::string(RISKSTAR_SOURCE_DIR) + "/weights/wind-256.safetensors";
  const std::string wind = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/wind.npy";
  expect_error("plan --map " + map + " --start 0,0 --goal 1,1 --min-safety 0.9 --precision bf16",
               {"--precision is only used with --heuristic learned"});
  expect_error("plan --map " + wind + " --start 0,0 --goal 15,15 --min-safety 0.8 --heuristic learned "
               "--weights " + weights + " --precision fp16",
               {"unknown --precision \"fp16\": use float32 or bf16"});
  expect_error("plan --map " + wind + " --start 0,0 --goal 15,15 --min-safety 0.8 --heuristic learned "
               "--weights " + weights + " --device cpu --precision bf16",
               {"--precision bf16 runs on the CUDA kernels only", "--device cuda"});
  expect_error("eval --maps " + map + " --min-safety 0.9 --heuristics bfs --precision bf16",
               {"--precision is given but --heuristics lists neither learned nor learned+prune"});
}

// The largest resident memory (kB) of `riskstar arguments`: run from a child process of its own, so
// that getrusage's RUSAGE_CHILDREN sees that run alone.
long peak_memory_kb(const std::string& arguments) {
  int pipe_ends[2];
  if (::pipe(pipe_ends) != 0) return -1;
  const pid_t child = ::fork();
  if (child == 0) {
    run_riskstar(arguments);
    rusage usage{};
    ::getrusage(RUSAGE_CHILDREN, &usage);
    const long peak = usage.ru_maxrss;
    const bool written = ::write(pipe_ends[1], &peak, sizeof peak) == sizeof peak;
    ::_exit(written ? 0 : 1);
  }
  ::close(pipe_ends[1]);
  long peak = -1;
  if (::read(pipe_ends[0], &peak, sizeof peak) != sizeof peak) peak = -1;
  ::close(pipe_ends[0]);
  ::waitpid(child, nullptr, 0);
  return peak;
}

// A queries file is read in time and memory in proportion to its size: the header's names were
// compared pair by pair (20 s for 60,000 columns; a header of a million commas never finished),
// and every field of a line was kept, 32 bytes for each comma of a line of commas (4.5 GB for
// 100 MB).
TEST(CliErrors, WideOrCommaFloodedQueriesFilesAreReadInLinearTimeAndMemory) {
  const auto map = temp_file("wide.txt", kExample);
  const auto out = temp_file("wide-out.csv", "");
  const std::string solve = "solve --maps " + map + " --out " + out + " --queries ";
  // 65,536 columns (the most), names alike in their first 120 bytes, so each comparison is slow.
  std::string header = "map,sx,sy,gx,gy,min_safety";
  for (int i = 0; i < 65530; ++i) header += "," + std::string(120, 'c') + std::to_string(i);
  const auto wide = temp_file("wide.csv", header + "\n0,0,0,1,1,0.9\n");
  const auto start = std::chrono::steady_clock::now();
  const CommandRun run = run_riskstar(solve + wide);
  const std::chrono::duration<double> took = std::chrono::steady_clock::now() - start;
  EXPECT_EQ(run.status, 0) << run.output;
  EXPECT_LT(took.count(), 5.0);
  expect_error(solve + temp_file("commas-header.csv", "map,sx,sy,gx,gy,min_safety" + std::string(1000000, ',') + "\n"),
               {"commas-header.csv: line 1: the header names 1000006 columns, more than the 65536"});
  const long peak = peak_memory_kb(
      solve + temp_file("commas.csv", "map,sx,sy,gx,gy,min_safety\n" + std::string(50000000, ',') + "\n"));
  EXPECT_GT(peak, 0);
  EXPECT_LT(peak, 800000) << "kB";
  expect_error(solve + temp_file("some-commas.csv", "map,sx,sy,gx,gy,min_safety\n" + std::string(1000, ',') + "\n"),
               {"some-commas.csv: line 2 has 1001 fields but the header names 6 columns"});
}

// A weights "file" that is a device was read to the 2 GiB limit before its first bytes were looked
// at: /dev/zero took 2.2 GB and 2.3 s to be refused, /dev/urandom 5 s. Its header length (0, or
// one of petabytes) settles it after 8 bytes now.
TEST(CliErrors, AWeightsDeviceIsRefusedByItsFirstBytes) {
  const std::string wind = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/wind.npy";
  const std::string plan = "plan --map " + wind + " --start 0,0 --goal 15,15 --min-safety 0.8 "
                           "--heuristic learned --device cpu --weights ";
  expect_error(plan + "/dev/zero", {"/dev/zero: header does not start with '{': not a safetensors file"});
  expect_error(plan + "/dev/urandom", {"/dev/urandom: header length", "not a safetensors file"});
  const long peak = peak_memory_kb(plan + "/dev/zero");
  EXPECT_GT(peak, 0);
  EXPECT_LT(peak, 1000000) << "kB";
  // A pipe of a whole model still loads.
  const CommandRun run = run_riskstar(plan + "/dev/stdin < " + RISKSTAR_SOURCE_DIR + "/weights/wind-128.safetensors");
  EXPECT_EQ(run.status, 0) << run.output;
}

// eval drew its cases (17 s for the seed's wind maps in a Debug build) before the first inference
// found that the model was trained for another map size; solve named the batch's "query 0" instead
// of a map. Both check the maps against the model first now.
TEST(CliErrors, AModelForAnotherMapSizeIsRefusedBeforeAnyWork) {
  riskstar::TransformerConfig config;
  config.rows = 4;
  config.cols = 5;
  config.d_model = 8;
  config.n_layers = 1;
  config.n_heads = 2;
  config.d_ff = 12;
  const auto model = temp_file("four-by-five.safetensors", "");
  riskstar::save_transformer(model, riskstar::random_transformer(config, 3));
  const std::string wind = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/wind.npy";
  const std::string too_small = "is 16 x 16 but " + model + " was trained for 4 x 5 maps";
  expect_error("eval --maps " + wind + " --min-safety 0.8 --cases 2 --quiet --heuristics learned "
               "--device cpu --weights " + model,
               {"learned heuristic: map 0 of " + wind + " " + too_small});
  const auto queries = temp_file("size.csv", "map,sx,sy,gx,gy,min_safety\n3,0,0,1,1,0.9\n");
  const auto out = temp_file("size-out.csv", "");
  expect_error("solve --maps " + wind + " --queries " + queries + " --out " + out +
                   " --heuristic learned --device cpu --weights " + model,
               {"learned heuristic: map 0 of " + wind + " " + too_small});
}

// solve opened (and so emptied) its --out file before it loaded the weights: a rerun with a bad
// weights file failed with the right message and destroyed the results of the run before.
TEST(CliErrors, SolveKeepsAnEarlierOutputWhenTheWeightsAreBad) {
  const auto map = temp_file("keep.txt", kExample);
  const auto queries = temp_file("keep.csv", "map,sx,sy,gx,gy,min_safety\n0,0,0,1,1,0.9\n");
  const auto out = temp_file("keep-out.csv", "earlier results\n");
  const auto bad = temp_file("keep.safetensors", "not a model");
  expect_error("solve --maps " + map + " --queries " + queries + " --out " + out +
                   " --heuristic learned --device cpu --weights " + bad,
               {"keep.safetensors", "not a safetensors file"});
  EXPECT_EQ(first_line_of(out), "earlier results");
}

// Bad weights files through the command: one line naming the file and what to do, exit status 2.
// The broken files are the shipped model edited in place (its header, or cut short).
TEST(CliErrors, BadWeightsFiles) {
  const std::string wind = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/wind.npy";
  std::ifstream in(std::string(RISKSTAR_SOURCE_DIR) + "/weights/wind-256.safetensors", std::ios::binary);
  const std::string shipped((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  ASSERT_GT(shipped.size(), 100000u);
  // Replace the first `from` (same length as `to`, so the header length stays right).
  auto edited = [&](const std::string& from, const std::string& to) {
    std::string bytes = shipped;
    const std::size_t at = bytes.find(from);
    EXPECT_NE(at, std::string::npos) << from;
    EXPECT_EQ(from.size(), to.size());
    return bytes.replace(at, from.size(), to);
  };
  const std::string bias = "\"blocks.0.attn.proj.bias\":{\"dtype\":\"F32\",\"shape\":[256]";
  const std::pair<std::string, std::vector<std::string>> cases[] = {
      {temp_file("truncated.safetensors", shipped.substr(0, 100000)), {"truncated.safetensors", "the file is truncated"}},
      {temp_file("not-weights.safetensors", "hello, not a model\n"),
       {"not-weights.safetensors", "not a safetensors file"}},
      {temp_file("missing.safetensors", edited("\"blocks.0.attn.proj.bias\"", "\"blocks.0.attn.proj.biaz\"")),
       {"missing.safetensors", "tensor blocks.0.attn.proj.bias is missing", "re-export the model"}},
      {temp_file("dtype.safetensors", edited(bias, "\"blocks.0.attn.proj.bias\":{\"dtype\":\"I32\",\"shape\":[256]")),
       {"dtype.safetensors", "blocks.0.attn.proj.bias has dtype I32", "F32 or BF16"}},
      {temp_file("shape.safetensors", edited(bias, "\"blocks.0.attn.proj.bias\":{\"dtype\":\"F32\",\"shape\":[255]")),
       {"shape.safetensors", "blocks.0.attn.proj.bias has shape [255]", "the header is corrupted"}},
      {"/nonexistent/weights.safetensors", {"/nonexistent/weights.safetensors", "cannot open the weights file"}},
  };
  for (const auto& [path, fragments] : cases) {
    const CommandRun run = run_riskstar("plan --map " + wind + " --start 0,0 --goal 15,15 --min-safety 0.8 "
                                        "--heuristic learned --device cpu --weights " + path);
    EXPECT_EQ(run.status, 2) << path << "\n" << run.output;
    for (const auto& fragment : fragments) {
      EXPECT_NE(run.output.find(fragment), std::string::npos) << "missing '" << fragment << "' in: " << run.output;
    }
    EXPECT_LE(std::count(run.output.begin(), run.output.end(), '\n'), 3) << run.output;
  }
}

}  // namespace
