#!/usr/bin/env bash
# Installs the Debian packages riskstar needs, only those that are missing.
# Usage: tools/install-deps.sh [--tests]   (--tests adds GoogleTest, Boost, Benchmark, PyTorch)
set -euo pipefail

packages=(cmake g++ make libeigen3-dev libcli11-dev nlohmann-json3-dev)
if [[ "${1:-}" == "--tests" ]]; then
  packages+=(libgtest-dev libbenchmark-dev libboost-dev python3-torch python3-numpy python3-pytest)
fi

missing=()
for package in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$package")
  fi
done
[[ ${#missing[@]} -eq 0 ]] && exit 0

echo "riskstar: installing missing Debian packages: ${missing[*]}" >&2
sudo=""
if [[ $(id -u) -ne 0 ]]; then
  command -v sudo >/dev/null || { echo "riskstar: need root or sudo to install ${missing[*]}" >&2; exit 1; }
  sudo="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
$sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
