#!/usr/bin/env bash
# Builds the CUDA binary on a machine without a GPU or a CUDA install: nvcc comes from
# PyPI into a virtual environment, and the stripped, gzipped binary lands in one folder
# to copy to the GPU machine (`scripts/gpu_checks.sh` runs every check from it there).
#
#   scripts/build_cuda.sh [OUT]        (default OUT: target/cuda-bundle)
#
# CUDA_VERSION (default 13.0) must not be newer than what the GPU's driver supports:
# candle's kernels are PTX that the driver compiles when they are first loaded.
# CUDA_COMPUTE_CAP (default 90: H100/H200; 89: RTX 4090) picks the PTX target.
# CUDA_TOOLS (default target/cuda-tools) is the virtual environment holding nvcc, and
# CUDA_TARGET_DIR (default target/cuda) cargo's target folder for this build.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/cuda-bundle}
version=${CUDA_VERSION:-13.0}
tools=${CUDA_TOOLS:-target/cuda-tools}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}

if [ ! -x "$tools/bin/python" ]; then
    python3 -m venv "$tools"
fi
"$tools/bin/pip" install -q "nvidia-cuda-nvcc==$version.*" "nvidia-cuda-crt==$version.*" \
    "nvidia-nvvm==$version.*" "nvidia-cuda-cccl==$version.*" "nvidia-cuda-runtime==$version.*"
CUDA_HOME=$("$tools/bin/python" -c 'import nvidia, os; print(os.path.join(nvidia.__path__[0], "cu13"))')
export CUDA_HOME PATH="$CUDA_HOME/bin:$PATH"
nvcc --version | tail -1
# cudarc opens the CUDA libraries at run time (vendor patch 0005); only candle's MoE
# kernels link the runtime, which the wheel ships under its versioned name.
ln -sf libcudart.so.13 "$CUDA_HOME/lib/libcudart.so"
export LIBRARY_PATH="$CUDA_HOME/lib${LIBRARY_PATH:+:$LIBRARY_PATH}"

# Its own target folder: the CPU build's artefacts stay as they are.
export CARGO_TARGET_DIR=${CUDA_TARGET_DIR:-target/cuda}
cargo build --release --locked -p bridgevla --features cuda

# Compressed, so that it travels with the repository to the GPU machine (the device
# tool carries at most 64 MiB; the stripped binary alone is about 63 MB).
mkdir -p "$out"
strip -o "$out/bridgevla" "$CARGO_TARGET_DIR/release/bridgevla"
gzip -9 -f "$out/bridgevla"
ls -l "$out"
