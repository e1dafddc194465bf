// Opens cuBLASLt on first use (see cublas_lt.h).
#include "kernels/cuda/cublas_lt.h"

#include <dlfcn.h>
#include <link.h>

#include <cublas_api.h>

#include <cstring>
#include <stdexcept>

namespace riskstar::cuda {
namespace {

// The soname of the cuBLAS release these headers declare: its ABI is kept within a major version.
const std::string& library_name() {
  static const std::string name = "libcublasLt.so." + std::to_string(CUBLAS_VER_MAJOR);
  return name;
}

// The folder (with its trailing '/') of the CUDA runtime this process loaded, or "" where none:
// the toolkit ships cuBLASLt beside it, also where the loader's search path does not name it.
std::string cuda_runtime_folder() {
  std::string folder;
  dl_iterate_phdr(
      [](dl_phdr_info* info, std::size_t, void* found) {
        const char* path = info->dlpi_name;
        if (path == nullptr || std::strstr(path, "/libcudart.so") == nullptr) return 0;
        const std::string text = path;
        *static_cast<std::string*>(found) = text.substr(0, text.rfind('/') + 1);
        return 1;
      },
      &folder);
  return folder;
}

CublasLt open_library() {
  void* handle = dlopen(library_name().c_str(), RTLD_NOW | RTLD_LOCAL);
  std::string error = handle == nullptr ? dlerror() : "";
  if (handle == nullptr) {
    const std::string folder = cuda_runtime_folder();
    if (!folder.empty()) handle = dlopen((folder + library_name()).c_str(), RTLD_NOW | RTLD_LOCAL);
  }
  if (handle == nullptr)
    throw std::runtime_error("cannot open " + library_name() + ", the CUDA toolkit's cuBLASLt (" +
                             error + "): add the toolkit's lib64 folder to LD_LIBRARY_PATH, or " +
                             "run with --device cpu");
  CublasLt library;
#define RISKSTAR_CUBLASLT_RESOLVE(name)                                                            \
  library.name = reinterpret_cast<decltype(library.name)>(dlsym(handle, "cublasLt" #name));       \
  if (library.name == nullptr)                                                                     \
    throw std::runtime_error(library_name() + " has no cublasLt" #name ": it is older than the " + \
                             "cuBLAS " + std::to_string(CUBLAS_VER_MAJOR) + "." +                  \
                             std::to_string(CUBLAS_VER_MINOR) + " this build was compiled for; " + \
                             "install a matching CUDA toolkit, or run with --device cpu");
  RISKSTAR_CUBLASLT_FUNCTIONS(RISKSTAR_CUBLASLT_RESOLVE)
#undef RISKSTAR_CUBLASLT_RESOLVE
  return library;  // the handle stays open for the process's life, as a linked library would
}

}  // namespace

const CublasLt& cublas_lt() {
  static const CublasLt library = open_library();  // a throw leaves it for the next call to retry
  return library;
}

bool cublas_lt_available(std::string* why) {
  try {
    cublas_lt();
    return true;
  } catch (const std::runtime_error& error) {
    if (why != nullptr) *why = error.what();
    return false;
  }
}

}  // namespace riskstar::cuda
