// The process-wide setting of dependent_launch.h.
#include "kernels/cuda/dependent_launch.h"

#include <cstdlib>
#include <string>

#include "kernels/cuda/cuda_check.cuh"

namespace riskstar::cuda {
namespace {

bool& dependent_launch_setting() {
  static bool enabled = [] {
    const char* value = std::getenv("RISKSTAR_CUDA_PDL");
    return value == nullptr || std::string(value) != "0";
  }();
  return enabled;
}

bool device_takes_dependent_launches() {
  static const bool takes = current_device_attribute(cudaDevAttrComputeCapabilityMajor) >= 9;
  return takes;
}

}  // namespace

bool set_dependent_launches(bool enabled) {
  const bool previous = dependent_launch_setting();
  dependent_launch_setting() = enabled;
  return previous;
}

bool dependent_launches_enabled() {
  return dependent_launch_setting() && device_takes_dependent_launches();
}

}  // namespace riskstar::cuda
