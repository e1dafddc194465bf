// Helpers the test files share: running the riskstar binary, catching the message of an
// InputError (the project's "bad input, here is how to fix it" error), and small maps.
#pragma once

#include <sys/wait.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <string>
#include <utility>
#include <vector>

#include <gtest/gtest.h>

#include "engine/errors.h"
#include "engine/risk_map.h"

namespace riskstar::test_support {

struct CommandRun {
  int status = -1;      // the exit status; -1 when the command could not run or was killed
  std::string output;   // stdout and stderr together
};

// Runs `RISKSTAR_BINARY arguments` through the shell.
inline CommandRun run_riskstar(const std::string& arguments) {
  const std::string command = std::string(RISKSTAR_BINARY) + " " + arguments + " 2>&1";
  CommandRun run;
  FILE* pipe = popen(command.c_str(), "r");
  if (!pipe) return run;
  std::array<char, 4096> buffer{};
  while (std::fgets(buffer.data(), buffer.size(), pipe)) run.output += buffer.data();
  const int raw = pclose(pipe);
  run.status = WIFEXITED(raw) ? WEXITSTATUS(raw) : -1;
  return run;
}

// The message of the InputError that `action` throws ("" and a test failure if none).
template <typename Action>
std::string error_of(Action action) {
  try {
    action();
  } catch (const InputError& error) {
    return error.what();
  }
  ADD_FAILURE() << "no InputError thrown";
  return "";
}

// A rows x cols map of the given risks (flat index x * cols + y).
inline RiskMap make_map(int rows, int cols, std::vector<double> risk) {
  RiskMap map;
  map.rows = rows;
  map.cols = cols;
  map.risk = std::move(risk);
  return map;
}

// ||out - ref|| / ||ref|| (L2 norms), infinity if any output is not finite: the CUDA tests'
// measure of a kernel's or a model's error against its CPU reference.
inline double relative_error(const std::vector<float>& out, const std::vector<float>& ref) {
  EXPECT_EQ(out.size(), ref.size());
  double diff = 0.0, norm = 0.0;
  for (std::size_t i = 0; i < std::min(out.size(), ref.size()); ++i) {
    if (!std::isfinite(out[i])) return INFINITY;
    diff += (double(out[i]) - ref[i]) * (double(out[i]) - ref[i]);
    norm += double(ref[i]) * ref[i];
  }
  return std::sqrt(diff / std::max(norm, 1e-300));
}

}  // namespace riskstar::test_support
