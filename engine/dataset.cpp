// Dataset generation: case selection, per-case targets on a thread pool, targets streamed into
// targets.npy at their final offsets, every file renamed into place once all are written.
#include "engine/dataset.h"

#include <fcntl.h>
#include <signal.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <charconv>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <mutex>
#include <stdexcept>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

#include "engine/errors.h"
#include "engine/files.h"
#include "engine/npy.h"
#include "engine/search.h"

namespace riskstar {
namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

std::string file_stem(const std::string& path) {
  return std::filesystem::path(path).stem().string();
}


// targets.npy opened once; workers write disjoint row ranges with pwrite. `path` is where it is
// written, `shown_as` what messages call it (its final name, not the temporary's).
class StreamedRows {
 public:
  StreamedRows(const std::string& path, const std::string& shown_as, std::size_t rows, std::size_t cols)
      : shown_as_(shown_as), cols_(cols) {
    fd_ = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (fd_ < 0) fail("cannot create");
    const std::string header = npy_header("<f4", {rows, cols});
    header_bytes_ = header.size();
    write_at(header.data(), header.size(), 0);
    // Reserve the full size up front so that a full disk shows now, not hours later.
    const auto total = static_cast<off_t>(header_bytes_ + rows * cols * sizeof(float));
    if (::ftruncate(fd_, total) != 0) fail("cannot size");
  }
  ~StreamedRows() {
    if (fd_ >= 0) ::close(fd_);
  }
  StreamedRows(const StreamedRows&) = delete;
  StreamedRows& operator=(const StreamedRows&) = delete;

  void write_rows(std::size_t first_row, const float* data, std::size_t rows) {
    write_at(data, rows * cols_ * sizeof(float), header_bytes_ + first_row * cols_ * sizeof(float));
  }
  void close() {
    if (fd_ >= 0 && ::close(fd_) != 0) {
      fd_ = -1;
      fail("cannot finish writing");
    }
    fd_ = -1;
  }

 private:
  [[noreturn]] void fail(const char* what) {
    throw InputError(shown_as_ + ": " + what + " the targets file (" + std::strerror(errno) +
                     "); check that the output directory is writable and has space");
  }
  void write_at(const void* data, std::size_t bytes, std::size_t offset) {
    const char* at = static_cast<const char*>(data);
    while (bytes > 0) {
      const ssize_t written = ::pwrite(fd_, at, bytes, static_cast<off_t>(offset));
      if (written < 0) {
        if (errno == EINTR) continue;
        fail("cannot write");
      }
      at += written;
      offset += static_cast<std::size_t>(written);
      bytes -= static_cast<std::size_t>(written);
    }
  }

  std::string shown_as_;
  std::size_t cols_;
  std::size_t header_bytes_ = 0;
  int fd_ = -1;
};

// The dataset's files, each written under a temporary name beside its final one
// (.<name>.partial-<pid>) and renamed into place only once every one is written and closed: a run
// that fails leaves the previous files as they were and removes its temporaries; one killed before
// the renames leaves only hidden temporaries, which a later run in the folder removes when that
// process is gone. meta.json marks a complete dataset: the old one is removed before the first
// rename and the new one renamed last, so a kill between renames leaves a folder without one.
class DatasetFiles {
 public:
  static constexpr const char* kNames[] = {"maps.npy", "cases.npy", "eps.npy", "targets.npy", "meta.json"};

  explicit DatasetFiles(const std::string& dir) {
    remove_stale_temporaries(dir);
    for (const char* name : kNames) {
      final_.push_back(dir + "/" + name);
      temporary_.push_back(dir + "/" + temporary_prefix(name) + std::to_string(::getpid()));
    }
  }
  ~DatasetFiles() {
    // unlink, not remove: never a folder that merely holds a temporary name.
    for (const std::string& path : temporary_) ::unlink(path.c_str());
  }
  DatasetFiles(const DatasetFiles&) = delete;
  DatasetFiles& operator=(const DatasetFiles&) = delete;

  // Where to write the file that `name` (one of kNames) will be, and what messages call it
  // meanwhile: its final path, the one the user named, not the hidden temporary.
  const std::string& temporary(std::string_view name) const { return temporary_[index_of(name)]; }
  const std::string& final_path(std::string_view name) const { return final_[index_of(name)]; }

  void commit() {
    const std::string& meta = final_.back();
    if (::unlink(meta.c_str()) != 0 && errno != ENOENT) {
      throw InputError(meta + ": cannot remove the previous dataset's meta.json (" + std::strerror(errno) +
                       "); check that the output directory is writable");
    }
    for (std::size_t i = 0; i < final_.size(); ++i) {
      if (::rename(temporary_[i].c_str(), final_[i].c_str()) != 0) {
        throw InputError(final_[i] + ": cannot move the finished file into place (" + std::strerror(errno) +
                         "); the folder holds no meta.json, an incomplete dataset: fix the folder and rerun");
      }
    }
    temporary_.clear();
  }

 private:
  // A temporary's name but for the pid of the run writing it. Appended, not "." + name + ...: g++ 12
  // warns falsely (-Wrestrict) on that.
  static std::string temporary_prefix(std::string_view name) {
    return std::string(".").append(name).append(".partial-");
  }

  // The pid in `file` where it is a temporary name a run gives one of kNames, with the pid as that
  // run writes it (no sign, no leading zero); else 0.
  static pid_t temporary_owner(const std::string& file) {
    for (const char* name : kNames) {
      const std::string prefix = temporary_prefix(name);
      if (file.compare(0, prefix.size(), prefix) != 0) continue;
      const std::string digits = file.substr(prefix.size());
      pid_t pid = 0;
      const auto parsed = std::from_chars(digits.data(), digits.data() + digits.size(), pid);
      if (parsed.ec == std::errc() && pid > 0 && std::to_string(pid) == digits) return pid;
    }
    return 0;
  }

  // Removes the temporaries in `dir` of runs that are gone (killed before they could remove their
  // own). A live process's are left: another run may be writing them. Nothing else is touched, and
  // what cannot be listed or removed is left as it is: stale files are no reason to fail this run.
  static void remove_stale_temporaries(const std::string& dir) {
    std::error_code error;
    for (std::filesystem::directory_iterator entry(dir, error), end; !error && entry != end; entry.increment(error)) {
      const pid_t pid = temporary_owner(entry->path().filename().string());
      // unlink, not remove: never a folder, even one under a temporary's name.
      if (pid > 0 && ::kill(pid, 0) == -1 && errno == ESRCH) ::unlink(entry->path().c_str());
    }
  }

  static std::size_t index_of(std::string_view name) {
    for (std::size_t i = 0; i < std::size(kNames); ++i) {
      if (name == kNames[i]) return i;
    }
    throw std::logic_error("not a dataset file: " + std::string(name));
  }

  std::vector<std::string> final_, temporary_;
};

// Progress on stderr, at most about once a second, from any worker.
class Progress {
 public:
  Progress(bool enabled, std::size_t total) : enabled_(enabled), total_(total), started_(Clock::now()) {}
  void add(std::size_t cases) {
    done_ += cases;
    if (!enabled_) return;
    std::unique_lock<std::mutex> lock(mutex_, std::try_to_lock);
    if (!lock.owns_lock() || seconds_since(last_) < 1.0) return;
    last_ = Clock::now();
    const double elapsed = seconds_since(started_);
    const std::size_t done = done_;
    std::fprintf(stderr, "dataset: %zu / %zu cases (%.1f%%), %.0f cases/s\n", done, total_,
                 100.0 * static_cast<double>(done) / static_cast<double>(std::max<std::size_t>(total_, 1)),
                 static_cast<double>(done) / std::max(elapsed, 1e-9));
  }

 private:
  bool enabled_;
  std::size_t total_;
  std::atomic<std::size_t> done_{0};
  std::mutex mutex_;
  Clock::time_point started_, last_ = Clock::now();
};

float clamp_target(int moves, float cap) {
  if (moves < 0) return cap;
  return std::min(static_cast<float>(moves), cap - 1.0f);
}

}  // namespace

MapSet load_map_set(const std::string& path, const std::string& split) {
  MapSet set;
  set.path = path;
  set.split = split;
  if (split.empty()) {
    set.maps = load_maps(path);
    for (std::size_t i = 0; i < set.maps.size(); ++i) set.source_index.push_back(static_cast<int>(i));
    return set;
  }
  // Only the split's maps are kept (the rest are checked as they stream past).
  set.maps = load_maps(path, [&](int map_count) {
    set.source_index = split_indices(path, split, map_count);
    if (set.source_index.empty()) {
      throw InputError(path + ": no map is in split '" + split +
                       "' of its split file; pick another --split or omit it to use every map");
    }
    return set.source_index;
  });
  return set;
}

double default_min_safety_for(const std::string& path) {
  const std::string stem = file_stem(path);
  if (stem.rfind("random", 0) == 0) return 0.9;
  if (stem.rfind("wind", 0) == 0) return 0.8;
  return 0.0;
}

TargetKind parse_target(const std::string& name) {
  if (name == "oracle") return TargetKind::oracle;
  if (name == "paper") return TargetKind::paper;
  throw InputError("unknown target '" + name + "'; use oracle or paper");
}

const char* target_name(TargetKind kind) { return kind == TargetKind::oracle ? "oracle" : "paper"; }

DatasetSummary write_dataset(const MapSet& set, const DatasetOptions& options,
                             const std::string& out_dir) {
  validate_case_filter(options.filter);
  if (set.maps.empty()) throw InputError(set.path + ": holds no maps");
  std::error_code error;
  if (std::filesystem::is_directory(out_dir, error)) {  // a missing folder is created below
    for (const char* name : DatasetFiles::kNames) check_output_file(out_dir + "/" + name);
  }
  const int rows = set.maps[0].rows, cols = set.maps[0].cols;
  for (std::size_t i = 0; i < set.maps.size(); ++i) {
    if (set.maps[i].rows != rows || set.maps[i].cols != cols) {
      throw InputError(set.path + ": map " + std::to_string(set.source_index[i]) + " is " +
                       std::to_string(set.maps[i].rows) + " x " + std::to_string(set.maps[i].cols) +
                       " but the first is " + std::to_string(rows) + " x " + std::to_string(cols) +
                       "; a dataset holds maps of one size");
    }
  }
  const int cells = rows * cols;
  const float cap = options.unreachable_cap > 0.0f ? options.unreachable_cap
                                                   : static_cast<float>(2 * (rows + cols));
  if (!(cap >= 2.0f)) {
    throw InputError("--unreachable-cap " + exact_number(cap) + " is below 2; give at least 2 moves, "
                     "or 0 for the default 2 * (rows + cols)");
  }

  DatasetSummary summary;
  summary.maps = set.maps.size();
  summary.unreachable_cap = cap;
  const auto selection_started = Clock::now();
  std::size_t qualifying = 0;
  std::vector<Case> cases = select_sampled_cases(set.maps, options.filter, options.threads,
                                                options.max_cases, options.seed, &qualifying);
  summary.cases = cases.size();
  summary.selection_seconds = seconds_since(selection_started);
  if (cases.empty()) {
    throw InputError(set.path + ": no case of " + std::to_string(set.maps.size()) +
                     " maps passes the filter (eps " + std::to_string(options.filter.min_safety) +
                     "); lower --min-moves or --min-manhattan, or check --min-safety");
  }
  if (options.progress) {
    std::fprintf(stderr, "dataset: %zu maps, %zu qualifying cases, %zu kept, selected in %.2f s\n",
                 set.maps.size(), qualifying, cases.size(), summary.selection_seconds);
  }

  std::filesystem::create_directories(out_dir, error);
  if (error) throw InputError(out_dir + ": cannot create the output directory (" + error.message() + ")");
  DatasetFiles files(out_dir);

  // Cases come in map order: map m owns rows [first[m], first[m + 1]).
  std::vector<std::size_t> first(set.maps.size() + 1, 0);
  for (const Case& c : cases) ++first[c.map + 1];
  for (std::size_t m = 0; m < set.maps.size(); ++m) first[m + 1] += first[m];

  const auto targets_started = Clock::now();
  StreamedRows targets(files.temporary("targets.npy"), files.final_path("targets.npy"), cases.size(),
                       static_cast<std::size_t>(cells));
  Progress progress(options.progress, cases.size());
  constexpr std::size_t kChunk = 2048;  // rows per write: bounded memory for any case count
  parallel_for(static_cast<int>(set.maps.size()), options.threads, [&](int m, int) {
    const RiskMap& map = set.maps[m];
    GoalFronts fronts;
    std::vector<std::vector<double>> best_from(static_cast<std::size_t>(cells));  // per start
    std::vector<float> buffer;
    std::vector<float> labels;
    Planner planner;
    SearchOptions exact;
    exact.min_safety = options.filter.min_safety;
    exact.initial_safety = options.filter.initial_safety;
    exact.heuristic = HeuristicKind::bfs;
    exact.prune = true;
    const ExpertLabelOptions expert{options.path_value, cap};
    const double floor = options.filter.min_safety * (1.0 - kSafetySlack);
    std::size_t chunk_first = first[m];
    for (std::size_t i = first[m]; i < first[m + 1]; ++i) {
      const Case& c = cases[i];
      if (fronts.goal() != c.goal) {
        fronts.compute(map, c.goal, options.filter.min_safety, options.filter.initial_safety);
      }
      std::vector<double>& best = best_from[c.start];
      if (best.empty()) best_safety_from_start(map, c.start, options.filter.initial_safety, floor, best);
      const std::size_t offset = buffer.size();
      buffer.resize(offset + static_cast<std::size_t>(cells));
      float* row = buffer.data() + offset;
      if (options.target == TargetKind::oracle) {
        for (int v = 0; v < cells; ++v) {
          row[v] = clamp_target(best[v] > 0.0 ? fronts.fewest_moves(v, best[v]) : -1, cap);
        }
      } else {
        const SearchResult result = planner.plan(map, c.start, c.goal, exact);
        if (!result.found()) {
          throw std::logic_error("case (" + std::to_string(c.start) + ", " + std::to_string(c.goal) +
                                 ") selected as feasible has no exact path");
        }
        expert_labels(map, fronts, best, result.path, expert, labels);
        for (int v = 0; v < cells; ++v) row[v] = labels[v] >= cap ? cap : std::min(labels[v], cap - 1.0f);
      }
      if (buffer.size() >= kChunk * static_cast<std::size_t>(cells) || i + 1 == first[m + 1]) {
        const std::size_t count = buffer.size() / static_cast<std::size_t>(cells);
        targets.write_rows(chunk_first, buffer.data(), count);
        progress.add(count);
        chunk_first += count;
        buffer.clear();
      }
    }
  });
  targets.close();
  summary.target_seconds = seconds_since(targets_started);

  save_maps(files.temporary("maps.npy"), set.maps, files.final_path("maps.npy"));
  std::vector<std::int32_t> case_array(cases.size() * 3);
  std::vector<float> eps(cases.size(), static_cast<float>(options.filter.min_safety));
  for (std::size_t i = 0; i < cases.size(); ++i) {
    case_array[3 * i] = cases[i].map;
    case_array[3 * i + 1] = cases[i].start;
    case_array[3 * i + 2] = cases[i].goal;
  }
  write_npy(files.temporary("cases.npy"), {cases.size(), 3}, case_array.data(), files.final_path("cases.npy"));
  write_npy(files.temporary("eps.npy"), {cases.size()}, eps.data(), files.final_path("eps.npy"));

  nlohmann::json meta = {
      {"rows", rows},
      {"cols", cols},
      {"target", target_name(options.target)},
      {"unreachable_cap", cap},
      {"cases", cases.size()},
      {"maps", set.maps.size()},
      {"source", set.path},
      {"split", set.split.empty() ? "all" : set.split},
      {"source_indices", set.source_index},
      {"min_safety", options.filter.min_safety},
      {"initial_safety", options.filter.initial_safety},
      {"filter", {{"max_endpoint_risk", options.filter.max_endpoint_risk},
                  {"min_manhattan", options.filter.min_manhattan},
                  {"min_moves", options.filter.min_moves}}},
      {"qualifying_cases", qualifying},
      {"sample_seed", options.max_cases > 0 ? nlohmann::json(options.seed) : nlohmann::json(nullptr)},
      {"case_order", "map, then goal, then start"},
      {"generated_by", "riskstar dataset"},
  };
  if (options.target == TargetKind::paper) {
    meta["path_value"] = options.path_value;
    meta["optimal_path_from"] = "exact ASD A* (bfs heuristic, pruning)";
  }
  std::ofstream meta_file(files.temporary("meta.json"));
  meta_file << meta.dump(2) << "\n";
  close_output_file(meta_file, files.final_path("meta.json"));
  files.commit();
  return summary;
}

}  // namespace riskstar
