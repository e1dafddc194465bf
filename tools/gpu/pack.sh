#!/usr/bin/env bash
# Makes, on this machine (no GPU needed), what the GPU scripts that take a pack carry (common.sh):
#   .deps/*.deb                    the Debian packages the device lacks: Google Benchmark's runtime
#                                  library (the only one the binaries link beyond the C/C++ runtime
#                                  and CUDA's), and the headers a build on the device would need
#   build-attn/pack/carry.tar.xz   this tree's CUDA binaries, stripped (BIN=build-attn/carry there)
#   build-attn/pack/base.tar.xz    with BASE=<commit>: the same binaries of that commit (unpack_base)
# Usage: [BASE=<commit>] tools/gpu/pack.sh [target...]
#   (default targets: riskstar_tests bench_inference_cuda riskstar; add profile_fused_phases or
#   profile_row_block_matmul where a script names them). Then, for example:
#   run(command="END=450 OUT=$OUT tools/gpu/norm_epilogue_check.sh", carry=[".deps", "build-attn/pack"])
set -euo pipefail
cd "$(dirname "$0")/../.."
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=(riskstar_tests bench_inference_cuda riskstar)

tools/install-deps.sh --tests
command -v ninja >/dev/null || { echo "pack.sh: needs ninja (apt-get install ninja-build)" >&2; exit 1; }
command -v xz >/dev/null || { echo "pack.sh: needs xz (apt-get install xz-utils)" >&2; exit 1; }
nvcc=${CUDACXX:-/usr/local/cuda/bin/nvcc}
[ -x "$nvcc" ] || { echo "pack.sh: no nvcc at $nvcc; set CUDACXX" >&2; exit 1; }

# .deps: downloaded once; dpkg -x unpacks them on the device (common.sh), never into /.
deb_packages=(libbenchmark1debian libbenchmark-dev libeigen3-dev nlohmann-json3-dev libcli11-dev
              libgtest-dev googletest)
mkdir -p .deps
grep -qx '.deps/' .git/info/exclude 2>/dev/null || echo '.deps/' >> .git/info/exclude
grep -qx 'build\*/' .git/info/exclude 2>/dev/null || echo 'build*/' >> .git/info/exclude
for package in "${deb_packages[@]}"; do
  compgen -G ".deps/${package}_*.deb" >/dev/null && continue
  (cd .deps && apt-get download "$package" >/dev/null 2>&1) ||
    { apt-get update -qq && (cd .deps && apt-get download "$package"); }
done

# Builds `targets` of the tree at $1 in $2 (the GPU host may lack this machine's AVX-512: no
# -march=native) and packs them, stripped, as $3.
build_and_pack() {
  local source=$1 build=$2 pack=$3
  mkdir -p "$build"
  cmake -S "$source" -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=Release -DRISKSTAR_CUDA=ON \
    -DRISKSTAR_NATIVE=OFF -DCMAKE_CUDA_COMPILER="$nvcc" "-DCMAKE_CUDA_ARCHITECTURES=80;90a" \
    -DBUILD_TESTING=ON -DRISKSTAR_BENCH=ON -DRISKSTAR_PYTHON=/usr/bin/python3 > "$build/pack-configure.log"
  ninja -C "$build" -j"$(nproc)" "${targets[@]}" > "$build/pack-build.log" ||
    { tail -30 "$build/pack-build.log"; echo "pack.sh: the build in $build failed" >&2; exit 1; }
  local staging
  staging=$(mktemp -d) && chmod 755 "$staging"
  for target in "${targets[@]}"; do
    local binary
    binary=$(find "$build" -type f -name "$target" -perm -u+x | head -1)
    [ -n "$binary" ] || { echo "pack.sh: no binary $target in $build" >&2; exit 1; }
    strip -o "$staging/$target" "$binary"
  done
  mkdir -p "$(dirname "$pack")"
  # xz's large window shares the binaries' common code: about 6 MB for the three default targets.
  tar -C "$staging" -cf - . | xz -T2 -9e > "$pack"
  rm -rf "$staging"
  echo "pack.sh: $pack: ${targets[*]} of $(git -C "$source" rev-parse --short HEAD)$(
    git -C "$source" diff --quiet HEAD || echo ' + uncommitted changes'), $(du -h "$pack" | cut -f1)"
}

build_and_pack . build-attn build-attn/pack/carry.tar.xz
# A base pack left from an earlier call would travel and be compared with: only BASE makes one.
[ -z "${BASE:-}" ] && rm -f build-attn/pack/base.tar.xz
mkdir -p build-attn/carry && tar -C build-attn/carry -xJf build-attn/pack/carry.tar.xz
if [ -n "${BASE:-}" ]; then
  worktree=build-attn/base-tree
  git worktree remove --force "$worktree" 2>/dev/null || rm -rf "$worktree"
  git worktree add --detach "$worktree" "$BASE" >/dev/null 2>&1
  build_and_pack "$worktree" build-attn/base-build build-attn/pack/base.tar.xz
  git worktree remove --force "$worktree"
fi

# What travels: the pack, .deps and the tracked tree must stay under the device's 64 MiB.
carried=$(du -cb build-attn/pack .deps | tail -1 | cut -f1)
tree=$(git ls-files -z | xargs -0 du -cb 2>/dev/null | tail -1 | cut -f1)
echo "pack.sh: carried $(( carried / 1048576 )) MiB + tree $(( tree / 1048576 )) MiB of the 64 MiB a call takes"
[ $(( carried + tree )) -lt $(( 64 * 1048576 )) ] ||
  { echo "pack.sh: over 64 MiB: pack fewer targets" >&2; exit 1; }
