// The batch pipeline: a bounded producer of heuristic tables and a pool of search workers.
#include "engine/batch_solve.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <exception>
#include <mutex>
#include <stdexcept>
#include <thread>

#include "engine/cases.h"

namespace riskstar {
namespace {
using Clock = std::chrono::steady_clock;
}

BatchOutcome solve_batch(std::span<const BatchQuery> queries, const BatchOptions& options,
                         const TableProvider* provider) {
  BatchOutcome outcome;
  const std::size_t count = queries.size();
  outcome.results.resize(count);
  if (options.prove) {
    outcome.proven_optimal.assign(count, 0);
    outcome.proof_us.assign(count, 0.0);
  }
  if (provider) outcome.no_path_corrected.assign(count, 0);
  const auto started = Clock::now();
  const int threads = resolve_threads(options.threads, static_cast<int>(std::min<std::size_t>(count, 1u << 30)));
  const std::size_t batch_size = static_cast<std::size_t>(std::max(1, options.batch_size));
  const std::size_t batch_count = (count + batch_size - 1) / batch_size;

  // Batch state, guarded by `mutex`: tables of inferred batches, released once searched.
  std::mutex mutex;
  std::condition_variable changed;
  std::vector<std::vector<HeuristicTable>> tables(provider ? batch_count : 0);
  std::vector<double> batch_seconds(provider ? batch_count : 0, 0.0);
  std::vector<std::size_t> remaining(batch_count, 0);
  for (std::size_t b = 0; b < batch_count; ++b) remaining[b] = std::min(batch_size, count - b * batch_size);
  std::size_t inferred = 0;   // batches whose tables are ready
  std::size_t finished = 0;   // batches fully searched (in order of completion count)
  std::exception_ptr failure;

  std::thread producer;
  if (provider) {
    producer = std::thread([&] {
      try {
        for (std::size_t b = 0; b < batch_count; ++b) {
          {
            std::unique_lock lock(mutex);
            changed.wait(lock, [&] {
              return failure || b < finished + static_cast<std::size_t>(std::max(1, options.batches_ahead));
            });
            if (failure) return;
          }
          const std::size_t begin = b * batch_size;
          const std::size_t size = std::min(batch_size, count - begin);
          std::vector<HeuristicTable> batch_tables;
          const auto t0 = Clock::now();
          (*provider)(queries.subspan(begin, size), batch_tables);
          const double seconds = std::chrono::duration<double>(Clock::now() - t0).count();
          std::lock_guard lock(mutex);
          tables[b] = std::move(batch_tables);
          batch_seconds[b] = seconds;
          outcome.provider_seconds += seconds;
          inferred = b + 1;
          changed.notify_all();
        }
      } catch (...) {
        std::lock_guard lock(mutex);
        failure = std::current_exception();
        changed.notify_all();
      }
    });
  }

  std::atomic<std::size_t> next{0};
  std::atomic<std::size_t> done{0};
  auto worker = [&] {
    Planner planner;
    try {
      for (std::size_t i = next++; i < count; i = next++) {
        const BatchQuery& q = queries[i];
        SearchResult& result = outcome.results[i];
        if (!provider) {
          result = planner.plan(*q.map, q.start, q.goal, q.options);
        } else {
          const std::size_t b = i / batch_size;
          const HeuristicTable* table = nullptr;
          double share_us = 0.0;
          {
            std::unique_lock lock(mutex);
            changed.wait(lock, [&] { return failure || b < inferred; });
            if (failure) return;
            table = &tables[b][i - b * batch_size];
            share_us = 1e6 * batch_seconds[b] / static_cast<double>(tables[b].size());
          }
          result = planner.plan(*q.map, q.start, q.goal, q.options, *table);
          result.heuristic_us += share_us;
          // A table that is not admissible can mark a reachable cell unreachable, so its "no path"
          // is only a claim: the exact search (the proof, unbounded then) confirms it or finds the
          // path, with or without prove.
          const bool table_no_path = result.status == SearchStatus::no_path;
          if (options.prove || table_no_path) {
            ProvenResult checked = prove_optimal(planner, *q.map, q.start, q.goal, q.options, result);
            if (options.prove) {
              outcome.proven_optimal[i] = checked.candidate_optimal;
              outcome.proof_us[i] = checked.proof_us;
            }
            outcome.no_path_corrected[i] = table_no_path && checked.result.found();
            // A check stopped by the label budget confirms nothing: no claim either way.
            if (table_no_path && !checked.result.found() && !checked.candidate_optimal) {
              checked.result.status = SearchStatus::budget_exceeded;
            }
            result = std::move(checked.result);
          }
          std::lock_guard lock(mutex);
          if (--remaining[b] == 0) {
            tables[b].clear();
            tables[b].shrink_to_fit();
            ++finished;
            changed.notify_all();
          }
        }
        ++done;
      }
    } catch (...) {
      std::lock_guard lock(mutex);
      if (!failure) failure = std::current_exception();
      changed.notify_all();
    }
  };
  std::vector<std::thread> pool;
  try {
    start_threads(pool, threads, [&](int) { worker(); }, [&] {
      next = count;  // the running workers take no more queries
      std::lock_guard lock(mutex);
      if (!failure) failure = std::make_exception_ptr(std::runtime_error("a worker thread did not start"));
      changed.notify_all();
    });
  } catch (...) {
    if (producer.joinable()) producer.join();
    throw;
  }

  if (options.progress) {
    double last = 0.0;
    bool printed = false;
    while (done.load() < count) {
      {
        std::lock_guard lock(mutex);
        if (failure) break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
      const double seconds = std::chrono::duration<double>(Clock::now() - started).count();
      if (seconds > 1.0 && seconds - last >= 1.0) {
        last = seconds;
        std::fprintf(stderr, "\r%zu / %zu queries, %.0f queries/s", done.load(), count,
                     static_cast<double>(done.load()) / seconds);
        printed = true;
      }
    }
    if (printed) std::fprintf(stderr, "\n");
  }
  for (auto& thread : pool) thread.join();
  if (producer.joinable()) producer.join();
  if (failure) std::rethrow_exception(failure);
  outcome.seconds = std::chrono::duration<double>(Clock::now() - started).count();
  return outcome;
}

}  // namespace riskstar
