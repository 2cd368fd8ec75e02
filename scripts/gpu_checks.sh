#!/usr/bin/env bash
# Every GPU figure of docs/results.md ("The GPU path"), in one run on a CUDA machine, from
# the binary `scripts/build_cuda.sh` bundles (nothing is compiled here):
#
#   scripts/gpu_checks.sh [BUNDLE] [OUT]   (defaults: target/cuda-bundle, $OUT or gpu-out)
#
# 1. the parity of the GPU's fallbacks with the CPU kernels (tiny fixture, f32 and bf16);
# 2. the 3B preset, random bf16 weights: both passes, median and p99 of 100 calls;
# 3. one 3B training step at batch 8 (vision tower and embeddings frozen, bf16 mixed
#    precision): time and peak GPU memory;
# 4. `bench --training --preset small` on the GPU and on this machine's CPU (a ratio);
# 5. this machine's CPU kernels, native (AVX-512 where it has it) against BRIDGEVLA_KERNELS=avx2.
# Run from the repository root (the fixture is read from the source tree).
set -uo pipefail
bundle=${1:-target/cuda-bundle}
out=${2:-${OUT:-gpu-out}}
mkdir -p "$out"
log="$out/gpu_checks.log"
exec > >(tee "$log") 2>&1
scratch=${SCRATCH:-/tmp/bridgevla-gpu}
mkdir -p "$scratch"
bin="$bundle/bridgevla"
if [ ! -x "$bin" ] && [ -f "$bin.gz" ]; then
    gunzip -c "$bin.gz" >"$scratch/bridgevla" && chmod +x "$scratch/bridgevla"
    bin="$scratch/bridgevla"
fi

# candle loads cuBLAS, cuRAND and NVRTC at run time: wherever this image keeps them.
for lib in libcudart.so.13 libcublas.so libcurand.so libnvrtc.so; do
    found=$(find /usr/local/cuda*/ /usr/lib/x86_64-linux-gnu /opt /usr/local/lib \
        -name "$lib*" 2>/dev/null | head -1)
    [ -n "$found" ] && export LD_LIBRARY_PATH="$(dirname "$found")${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
done
echo "LD_LIBRARY_PATH=${LD_LIBRARY_PATH:-}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
date -u

# The peak of nvidia-smi's used memory while "$@" runs, sampled every 100 ms.
with_peak_memory() {
    local samples="$scratch/memory.$1"
    shift
    nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 100 >"$samples" &
    local sampler=$!
    "$@"
    local status=$?
    kill "$sampler" 2>/dev/null
    wait "$sampler" 2>/dev/null
    echo "peak GPU memory: $(sort -n "$samples" | tail -1) MiB"
    return $status
}

step() { echo; echo "== $* ($(date -u +%T))"; }
failures=0

step "1. GPU fallbacks against the CPU kernels (the transformers fixture)"
fixture=crates/bridgevla-model/tests/fixtures/tiny-paligemma
for dtype in f32 bf16; do
    "$bin" bench --parity --checkpoint "$fixture" --device cuda --dtype "$dtype" \
        --json "$out/parity_$dtype.json" || failures=$((failures + 1))
done

step "2. the 3B preset, bf16, both passes"
ckpt="$scratch/paligemma-3b-random"
[ -f "$ckpt/model.safetensors.index.json" ] ||
    "$bin" preset paligemma-3b-pt-224 --random-weights --dtype bf16 --out "$ckpt" ||
    failures=$((failures + 1))
with_peak_memory latency "$bin" bench --checkpoint "$ckpt" --device cuda --dtype bf16 --calls 100 \
    --json "$out/latency_3b_bf16.json" || failures=$((failures + 1))

step "3. one 3B training step, batch 8, bf16 mixed precision"
with_peak_memory training "$bin" bench --training --preset paligemma-3b-pt-224 --checkpoint "$ckpt" \
    --device cuda --dtype bf16 --batch 8 --calls 3 --json "$out/training_3b_bf16.json" ||
    failures=$((failures + 1))

step "4. small preset's training step: GPU, then this machine's CPU"
"$bin" bench --training --preset small --device cuda --calls 10 --json "$out/training_small_cuda.json" ||
    failures=$((failures + 1))
"$bin" bench --training --preset small --device cpu --calls 3 --json "$out/training_small_cpu.json" ||
    failures=$((failures + 1))
echo "CPU threads: $(nproc)"

step "5. this machine's CPU kernel paths: 12 stage-1 steps native and held to AVX2"
grep -o -m1 'avx512f' /proc/cpuinfo || echo "no AVX-512 here: both runs take the same path"
for path in native avx2; do
    BRIDGEVLA_KERNELS=$path "$bin" pretrain --steps 12 --batch 4 --save-every 12 \
        --out "$scratch/kernels_$path" > /dev/null || failures=$((failures + 1))
    cut -d, -f1-3 "$scratch/kernels_$path/metrics.jsonl" > "$out/kernels_$path.txt"
done
cmp -s "$out/kernels_native.txt" "$out/kernels_avx2.txt" &&
    echo "the two paths' losses agree bit for bit" ||
    { echo "the two paths' losses part:"; paste "$out/kernels_native.txt" "$out/kernels_avx2.txt" | head -12; }

step "done: $failures step(s) failed"
exit "$failures"
