// Dataset directories: a small round trip through read_npy for both targets, sampling, thread
// independence, and the `riskstar dataset` command.
#include <gtest/gtest.h>

#include "test_support.h"

#include <signal.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "engine/dataset.h"
#include "engine/errors.h"
#include "engine/npy.h"
#include "engine/random_maps.h"
#include "engine/search.h"

namespace riskstar {
namespace {

using test_support::CommandRun;
using test_support::error_of;
using test_support::run_riskstar;

std::string temp_dir(const std::string& name) {
  const auto dir = std::filesystem::temp_directory_path() /
                   ("riskstar_dataset_" + std::to_string(::getpid()) + "_" + name);
  std::filesystem::remove_all(dir);
  return dir.string();
}

MapSet small_set() {
  RandomMapOptions options;
  options.rows = 8;
  options.cols = 8;
  options.max_risk = 0.04;
  MapSet set;
  set.path = "generated";
  set.maps = generate_random_maps(options, 3, 21);
  set.source_index = {0, 1, 2};
  return set;
}

DatasetOptions small_options(TargetKind target) {
  DatasetOptions options;
  options.target = target;
  options.filter.min_safety = 0.9;
  options.filter.min_manhattan = 4;
  options.filter.min_moves = 6;
  options.threads = 2;
  options.progress = false;
  return options;
}

// small_options' oracle targets for a seeded sample of 40 cases, a quick dataset of pinned bytes.
DatasetOptions sampled_options() {
  DatasetOptions options = small_options(TargetKind::oracle);
  options.max_cases = 40;
  options.seed = 5;
  return options;
}

// The exact search a target is checked against: ASD A* at small_options' eps, bfs heuristic, pruning.
SearchOptions exact_search() {
  SearchOptions exact;
  exact.min_safety = 0.9;
  exact.heuristic = HeuristicKind::bfs;
  exact.prune = true;
  return exact;
}

// Row i of a cases.npy.
struct StoredCase {
  int map, start, goal;
};
StoredCase case_at(const NpyArray& cases, std::size_t i) {
  return {static_cast<int>(cases.values[3 * i]), static_cast<int>(cases.values[3 * i + 1]),
          static_cast<int>(cases.values[3 * i + 2])};
}

nlohmann::json read_json(const std::string& path) {
  std::ifstream in(path);
  return nlohmann::json::parse(in);
}

std::string file_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

TEST(Dataset, OracleRoundTrip) {
  const MapSet set = small_set();
  const std::string dir = temp_dir("oracle");
  const DatasetSummary summary = write_dataset(set, small_options(TargetKind::oracle), dir);
  ASSERT_GT(summary.cases, 50u);
  EXPECT_EQ(summary.unreachable_cap, 32.0f);  // 2 * (8 + 8)

  const NpyArray maps = read_npy(dir + "/maps.npy");
  const NpyArray cases = read_npy(dir + "/cases.npy");
  const NpyArray eps = read_npy(dir + "/eps.npy");
  const NpyArray targets = read_npy(dir + "/targets.npy");
  EXPECT_EQ(maps.shape, (std::vector<std::size_t>{3, 8, 8}));
  EXPECT_EQ(cases.shape, (std::vector<std::size_t>{summary.cases, 3}));
  EXPECT_EQ(eps.shape, (std::vector<std::size_t>{summary.cases}));
  EXPECT_EQ(targets.shape, (std::vector<std::size_t>{summary.cases, 64}));
  for (std::size_t i = 0; i < maps.values.size(); ++i) {
    EXPECT_EQ(maps.values[i], set.maps[i / 64].risk[i % 64]);  // generated maps are float32 already
  }

  Planner planner;
  for (std::size_t i = 0; i < summary.cases; ++i) {
    const auto [m, start, goal] = case_at(cases, i);
    ASSERT_GE(m, 0);
    ASSERT_LT(m, 3);
    EXPECT_FLOAT_EQ(eps.values[i], 0.9f);
    const RiskMap& map = set.maps[m];
    const SearchResult truth = planner.plan(map, start, goal, exact_search());
    ASSERT_TRUE(truth.found());
    const double* row = &targets.values[i * 64];
    EXPECT_EQ(row[start], truth.moves);
    EXPECT_EQ(row[goal], 0.0);
    const HeuristicTable oracle = oracle_table(map, start, goal, 0.9);
    for (int v = 0; v < 64; ++v) {
      const double expected = std::isinf(oracle.values[v]) ? 32.0 : std::min<double>(oracle.values[v], 31.0);
      ASSERT_EQ(row[v], expected) << "case " << i << " cell " << v;
      if (!map.passable(v)) {
        EXPECT_EQ(row[v], 32.0);
      }
    }
  }

  const nlohmann::json meta = read_json(dir + "/meta.json");
  EXPECT_EQ(meta["rows"], 8);
  EXPECT_EQ(meta["cols"], 8);
  EXPECT_EQ(meta["target"], "oracle");
  EXPECT_EQ(meta["unreachable_cap"], 32.0);
  EXPECT_EQ(meta["cases"], summary.cases);
  EXPECT_EQ(meta["maps"], 3);
  EXPECT_EQ(meta["source"], "generated");
  EXPECT_EQ(meta["split"], "all");
  std::filesystem::remove_all(dir);
}

TEST(Dataset, CapClampsFiniteTargets) {
  DatasetOptions options = small_options(TargetKind::oracle);
  options.unreachable_cap = 8.0f;  // below most optimal lengths: finite values clamp to 7
  const std::string dir = temp_dir("cap");
  write_dataset(small_set(), options, dir);
  const NpyArray targets = read_npy(dir + "/targets.npy");
  std::size_t clamped = 0, capped = 0;
  for (double value : targets.values) {
    EXPECT_LE(value, 8.0);
    clamped += value == 7.0;
    capped += value == 8.0;
  }
  EXPECT_GT(clamped, 0u);
  EXPECT_GT(capped, 0u);
  EXPECT_EQ(read_json(dir + "/meta.json")["unreachable_cap"], 8.0);
  std::filesystem::remove_all(dir);
}

TEST(Dataset, PaperTargetFollowsTheExpertRules) {
  DatasetOptions options = small_options(TargetKind::paper);
  options.path_value = 0.5f;
  const MapSet set = small_set();
  const std::string dir = temp_dir("paper");
  const DatasetSummary summary = write_dataset(set, options, dir);
  const NpyArray cases = read_npy(dir + "/cases.npy");
  const NpyArray targets = read_npy(dir + "/targets.npy");
  Planner planner;
  for (std::size_t i = 0; i < summary.cases; ++i) {
    const auto [m, start, goal] = case_at(cases, i);
    ASSERT_GE(m, 0);
    ASSERT_LT(m, 3);
    const RiskMap& map = set.maps[m];
    const SearchResult truth = planner.plan(map, start, goal, exact_search());
    const HeuristicTable oracle = oracle_table(map, start, goal, 0.9);
    std::vector<char> on_path(64, 0);
    for (int v : truth.path) on_path[v] = 1;
    const double* row = &targets.values[i * 64];
    for (int v = 0; v < 64; ++v) {
      const double manhattan = std::abs(map.x_of(v) - map.x_of(goal)) + std::abs(map.y_of(v) - map.y_of(goal));
      const double expected = v == goal ? 0.0 : on_path[v] ? 0.5 : std::isinf(oracle.values[v]) ? 32.0 : manhattan;
      ASSERT_EQ(row[v], expected) << "case " << i << " cell " << v;
    }
  }
  EXPECT_EQ(read_json(dir + "/meta.json")["target"], "paper");
  std::filesystem::remove_all(dir);
}

TEST(Dataset, SampleIsSeededAndThreadsDoNotChangeTheFiles) {
  DatasetOptions options = sampled_options();
  const std::string a = temp_dir("a"), b = temp_dir("b"), c = temp_dir("c");
  options.threads = 1;
  EXPECT_EQ(write_dataset(small_set(), options, a).cases, 40u);
  options.threads = 2;
  write_dataset(small_set(), options, b);
  options.seed = 6;
  write_dataset(small_set(), options, c);
  for (const char* file : {"/cases.npy", "/targets.npy", "/eps.npy", "/maps.npy"}) {
    EXPECT_EQ(file_bytes(a + file), file_bytes(b + file)) << file;
  }
  EXPECT_NE(file_bytes(a + "/cases.npy"), file_bytes(c + "/cases.npy"));
  for (const auto& dir : {a, b, c}) std::filesystem::remove_all(dir);
}

// The names in a folder, hidden ones included.
std::set<std::string> entries(const std::string& dir) {
  std::set<std::string> names;
  for (const auto& entry : std::filesystem::directory_iterator(dir)) names.insert(entry.path().filename().string());
  return names;
}

const std::set<std::string> kDatasetFiles = {"cases.npy", "eps.npy", "maps.npy", "meta.json", "targets.npy"};

// FNV-1a of a file's bytes: a pinned fingerprint of what the writer wrote.
std::uint64_t fingerprint(const std::string& path) {
  std::uint64_t hash = 14695981039346656037ull;
  for (const char byte : file_bytes(path)) hash = (hash ^ static_cast<unsigned char>(byte)) * 1099511628211ull;
  return hash;
}

// The files are written under temporary names and renamed into place when all are complete: a
// finished run leaves exactly the five files, byte for byte what the writer wrote before it used
// temporaries (fingerprints pinned from that writer), also when it replaces an older dataset.
TEST(Dataset, FinishedRunLeavesOnlyTheDatasetFilesWithUnchangedBytes) {
  DatasetOptions options = sampled_options();
  const std::string dir = temp_dir("finished");
  write_dataset(small_set(), options, dir);
  EXPECT_EQ(entries(dir), kDatasetFiles);
  const std::vector<std::pair<std::string, std::uint64_t>> pinned = {
      {"cases.npy", 11182161703190607492ull}, {"eps.npy", 7232402990638129427ull},
      {"maps.npy", 7481487920104821050ull},   {"meta.json", 13516075232540258270ull},
      {"targets.npy", 2198257773500836220ull}};
  for (const auto& [file, hash] : pinned) {
    EXPECT_EQ(fingerprint(dir + "/" + file), hash) << file;
  }
  // Over an older dataset (another sample): the same files as in a fresh folder.
  options.seed = 6;
  const std::string fresh = temp_dir("finished_fresh");
  write_dataset(small_set(), options, fresh);
  write_dataset(small_set(), options, dir);
  EXPECT_EQ(entries(dir), kDatasetFiles);
  for (const auto& file : kDatasetFiles) EXPECT_EQ(fingerprint(dir + "/" + file), fingerprint(fresh + "/" + file)) << file;
  std::filesystem::remove_all(dir);
  std::filesystem::remove_all(fresh);
}

// A run that fails leaves the previous dataset byte for byte and no temporary behind: where the
// disk refuses the targets (RLIMIT_FSIZE stands in for a full disk) and where a later file cannot
// be created after the targets were complete. A killed run once left a full-size targets.npy,
// partly zero, beside the older cases.npy and meta.json. The messages name the file the user asked
// for (out/targets.npy), not the hidden temporary it was being written as.
TEST(Dataset, FailedRunLeavesThePreviousDatasetUntouched) {
  DatasetOptions options = sampled_options();
  const std::string dir = temp_dir("failed");
  write_dataset(small_set(), options, dir);
  std::vector<std::uint64_t> before;
  for (const auto& file : kDatasetFiles) before.push_back(fingerprint(dir + "/" + file));
  const auto expect_untouched = [&](const std::set<std::string>& extra) {
    std::set<std::string> expected = kDatasetFiles;
    expected.insert(extra.begin(), extra.end());
    EXPECT_EQ(entries(dir), expected);
    std::size_t i = 0;
    for (const auto& file : kDatasetFiles) EXPECT_EQ(fingerprint(dir + "/" + file), before[i++]) << file;
  };
  options.seed = 6;  // another sample: every file would change

  // The disk refuses the targets file past 4 KiB (it needs about 10).
  rlimit limit{};
  ASSERT_EQ(::getrlimit(RLIMIT_FSIZE, &limit), 0);
  const rlimit saved = limit;
  limit.rlim_cur = 4096;
  const auto old_handler = ::signal(SIGXFSZ, SIG_IGN);  // EFBIG instead of the signal
  ASSERT_EQ(::setrlimit(RLIMIT_FSIZE, &limit), 0);
  const std::string full = error_of([&] { write_dataset(small_set(), options, dir); });
  ::setrlimit(RLIMIT_FSIZE, &saved);
  ::signal(SIGXFSZ, old_handler);
  EXPECT_EQ(full.rfind(dir + "/targets.npy: cannot ", 0), 0u) << full;
  EXPECT_NE(full.find("the targets file"), std::string::npos) << full;
  EXPECT_EQ(full.find(".partial-"), std::string::npos) << full;
  expect_untouched({});

  // A later file's temporary name (dataset.h) is taken by a folder: the finished targets go too.
  for (const auto& [file, failure] : {std::pair{"maps.npy", "cannot open for writing"},
                                      std::pair{"meta.json", "write failed"}}) {
    const std::string blocker = "." + std::string(file) + ".partial-" + std::to_string(::getpid());
    std::filesystem::create_directories(dir + "/" + blocker + "/inside");
    const std::string blocked = error_of([&] { write_dataset(small_set(), options, dir); });
    EXPECT_EQ(blocked.rfind(dir + "/" + file + ": " + failure, 0), 0u) << blocked;
    EXPECT_EQ(blocked.find(".partial-"), std::string::npos) << blocked;
    expect_untouched({blocker});
    std::filesystem::remove_all(dir + "/" + blocker);
  }

  // A final name taken by a folder is refused before any work, with nothing written.
  const std::string other = temp_dir("failed_folder");
  std::filesystem::create_directories(other + "/meta.json");
  const std::string folder = error_of([&] { write_dataset(small_set(), options, other); });
  EXPECT_NE(folder.find("meta.json: is a folder"), std::string::npos) << folder;
  EXPECT_EQ(entries(other), (std::set<std::string>{"meta.json"}));
  std::filesystem::remove_all(dir);
  std::filesystem::remove_all(other);
}

// A run killed by SIGKILL leaves its hidden temporaries behind; a later run in the folder removes
// those of processes that are gone, and only those: a live process's (another run writing) and
// every name the writer does not give stay.
TEST(Dataset, LaterRunRemovesTheTemporariesOfDeadRuns) {
  // A pid no process has: a child's, exited and reaped.
  const pid_t dead = ::fork();
  ASSERT_GE(dead, 0);
  if (dead == 0) ::_exit(0);
  ASSERT_EQ(::waitpid(dead, nullptr, 0), dead);
  // A live pid other than this process's (whose temporaries this run writes itself): a child that
  // waits until its pipe closes.
  int pipe_ends[2];
  ASSERT_EQ(::pipe(pipe_ends), 0);
  const pid_t live = ::fork();
  ASSERT_GE(live, 0);
  if (live == 0) {
    ::close(pipe_ends[1]);
    char byte;
    while (::read(pipe_ends[0], &byte, 1) < 0 && errno == EINTR) {
    }
    ::_exit(0);
  }
  ::close(pipe_ends[0]);
  ASSERT_NE(live, dead);

  const std::string dir = temp_dir("stale");
  std::filesystem::create_directories(dir);
  const std::string d = std::to_string(dead);
  const std::set<std::string> stale = {".maps.npy.partial-" + d, ".targets.npy.partial-" + d,
                                       ".meta.json.partial-" + d};
  const std::set<std::string> kept = {".targets.npy.partial-" + std::to_string(live),  // a live run's
                                      // Not a temporary's name as a run writes it:
                                      ".maps.npy.partial-0" + d, ".maps.npy.partial-" + d + ".bak",
                                      ".maps.npy.partial-", ".maps.npy.partial-99999999999999999999",
                                      "maps.npy.partial-" + d, ".other.npy.partial-" + d};
  for (const auto& names : {stale, kept}) {
    for (const auto& name : names) std::ofstream(dir + "/" + name) << "left by a run";
  }
  write_dataset(small_set(), small_options(TargetKind::oracle), dir);
  ::close(pipe_ends[1]);
  ASSERT_EQ(::waitpid(live, nullptr, 0), live);
  std::set<std::string> expected = kDatasetFiles;
  expected.insert(kept.begin(), kept.end());
  EXPECT_EQ(entries(dir), expected);
  for (const auto& name : kept) EXPECT_EQ(file_bytes(dir + "/" + name), "left by a run") << name;
  std::filesystem::remove_all(dir);
}

TEST(DatasetCommand, SeedTestSplitSample) {
  const std::string maps = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/random.npy";
  const std::string dir = temp_dir("cli");
  const CommandRun run = run_riskstar("dataset --maps " + maps + " --split test --cases 100 --seed 3 "
                                      "--threads 2 --out " + dir);
  ASSERT_EQ(run.status, 0) << run.output;
  EXPECT_NE(run.output.find("using 0.90 from the file name"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("cases/s"), std::string::npos) << run.output;
  EXPECT_EQ(read_npy(dir + "/targets.npy").shape, (std::vector<std::size_t>{100, 256}));
  EXPECT_EQ(read_npy(dir + "/maps.npy").shape[0], 39u);  // the clean test split of random.npy
  const nlohmann::json meta = read_json(dir + "/meta.json");
  EXPECT_EQ(meta["split"], "test");
  EXPECT_EQ(meta["unreachable_cap"], 64.0);
  EXPECT_EQ(meta["min_safety"], 0.9);
  std::filesystem::remove_all(dir);
}

TEST(DatasetCommand, BadInputExitsTwoWithAHint) {
  const std::string maps = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/random.npy";
  CommandRun run = run_riskstar("dataset --maps " + maps + " --target best --out " + temp_dir("bad"));
  EXPECT_EQ(run.status, 2);
  EXPECT_NE(run.output.find("unknown target 'best'; use oracle or paper"), std::string::npos) << run.output;
  // A map file whose name gives no eps needs --min-safety.
  const std::string dir = temp_dir("noeps");
  std::filesystem::create_directories(dir);
  std::ofstream(dir + "/city.txt") << "0 0 0\n0 0 0\n0 0 0\n";
  run = run_riskstar("dataset --maps " + dir + "/city.txt --out " + dir + "/out");
  EXPECT_EQ(run.status, 2);
  EXPECT_NE(run.output.find("pass --min-safety"), std::string::npos) << run.output;
  std::filesystem::remove_all(dir);
}

// A cap below 2 names --unreachable-cap and what it takes (it said "unreachable cap must be >= 2,
// got 1.000000").
TEST(DatasetCommand, UnreachableCapBelowTwoNamesTheOption) {
  const std::string maps = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/random.npy";
  const std::string dir = temp_dir("cap");
  const CommandRun run = run_riskstar("dataset --maps " + maps + " --target oracle --unreachable-cap 1.5 --out " + dir);
  EXPECT_EQ(run.status, 2) << run.output;
  EXPECT_NE(run.output.find("--unreachable-cap 1.5 is below 2; give at least 2 moves, or 0 for the default "
                            "2 * (rows + cols)"),
            std::string::npos)
      << run.output;
  EXPECT_FALSE(std::filesystem::exists(dir + "/meta.json"));
  std::filesystem::remove_all(dir);
}

// --out naming a file (or a path through one) failed with "cannot create the output directory
// (Not a directory)" only after the cases were drawn, minutes for the seed's maps.
TEST(DatasetCommand, AFileWhereTheOutputFolderBelongsIsRefusedFirst) {
  const std::string dir = temp_dir("file-out");
  std::filesystem::create_directories(dir);
  std::ofstream(dir + "/city.txt") << "0 0 0\n0 0 0\n0 0 0\n";
  const std::string dataset = "dataset --maps " + dir + "/city.txt --min-safety 0.5 --min-moves 0 "
                              "--min-manhattan 0 --out ";
  for (const std::string& out : {dir + "/city.txt", dir + "/city.txt/ds"}) {
    const CommandRun run = run_riskstar(dataset + out);
    EXPECT_EQ(run.status, 2) << run.output;
    EXPECT_NE(run.output.find(out + ": "), std::string::npos) << run.output;
    EXPECT_NE(run.output.find("is a file, not a folder; the output is a folder"), std::string::npos)
        << run.output;
    EXPECT_EQ(run.output.find("qualifying cases"), std::string::npos) << "cases were drawn first: " << run.output;
  }
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace riskstar
