#!/usr/bin/env bash
# Builds `fantasyvln` with `--features cuda` (and NCCL) on a machine without a GPU or a CUDA
# toolkit, from NVIDIA's compiler, headers and libraries as Python wheels of the package registry.
#
#   tools/gpu/build.sh            # venv + toolchain + stripped binary in out/gpu/fantasyvln
#                                 # and out/gpu/fantasyvln.xz (copy that one to a GPU machine)
#   tools/gpu/build.sh --env      # only the venv and the link folder; prints the variables to export
#   tools/gpu/build.sh --check    # `cargo check --features cuda,nccl` (kernels compiled), no link
#
# Environment (all optional):
#   GPU_VENV          venv folder (default: <repo>/.gpu-venv, ignored by git)
#   CUDA_COMPUTE_CAP  compute capability the kernels are built for (default 90: H100/H200)
#   GPU_FEATURES      cargo features (default "cuda,nccl"; "cuda" builds without NCCL)
#   GPU_OUT           folder for the binary (default <repo>/out/gpu)
#
# Why CUDA 13.0: the target H100/H200 machines run driver 580 (CUDA 13.0) with PyTorch cu130; PTX
# from a newer toolkit would not load there. candle-kernels 0.11.1 and cudarc 0.19.10 compile with
# 13.0. The wheels' nvcc pulls the newest nvvm, whose PTX the 13.0 ptxas rejects, so nvvm is pinned.
#
# Linking: candle-core 0.11.1 links cudarc dynamically, so the link needs libcuda, which belongs to
# the GPU driver. A stub (soname libcuda.so.1, every `cu*` entry of cudarc's driver bindings,
# each returning CUDA_ERROR_NO_DEVICE) stands in for the link; on a GPU machine the driver's
# libcuda.so.1 is loaded instead. On a CPU machine, with LD_LIBRARY_PATH at the stub and the wheels'
# libraries (`--env` prints it), the binary runs and every CUDA device fails with a clean error.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
mode=${1:-build}
venv=${GPU_VENV:-$root/.gpu-venv}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
features=${GPU_FEATURES:-cuda,nccl}
out=${GPU_OUT:-$root/out/gpu}

# The pinned wheels: CUDA 13.0's compiler, headers and the libraries the link names.
wheels=(
    "nvidia-cuda-nvcc==13.0.88"
    "nvidia-nvvm==13.0.88"
    "nvidia-cuda-runtime==13.0.*"
    "nvidia-cuda-cccl==13.0.*"
    "nvidia-cuda-crt==13.0.*"
    "nvidia-cublas==13.0.*"
    "nvidia-curand==10.4.0.*"
    "nvidia-cuda-nvrtc==13.0.*"
    "nvidia-nccl-cu13>=2.27,<3"
)

stamp="$venv/.fantasyvln-wheels"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "${wheels[*]}" ]; then
    echo "== venv $venv: installing CUDA 13.0 wheels" >&2
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet "${wheels[@]}"
    echo "${wheels[*]}" >"$stamp"
fi
site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
cuda_root="$site/nvidia/cu13"
[ -x "$cuda_root/bin/nvcc" ] || { echo "error: no nvcc at $cuda_root/bin/nvcc" >&2; exit 1; }
nccl_lib="$site/nvidia/nccl/lib"
[ -d "$nccl_lib" ] || { echo "error: no NCCL libraries at $nccl_lib" >&2; exit 1; }

# The link folder: unversioned names for the wheels' libraries, and the libcuda stub.
link="$venv/link"
mkdir -p "$link"
for lib in "$cuda_root"/lib/lib*.so.* "$nccl_lib"/lib*.so.*; do
    base=$(basename "$lib")
    ln -sf "$lib" "$link/${base%%.so.*}.so"
done
cudarc_src=$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-0.19.10 2>/dev/null | head -1 || true)
if [ -z "$cudarc_src" ]; then
    (cd "$root" && cargo fetch --quiet)
    cudarc_src=$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-0.19.10 | head -1)
fi
if [ ! -f "$link/libcuda.so.1" ]; then
    echo "== libcuda stub from $cudarc_src/src/driver/sys/mod.rs" >&2
    grep -o 'pub unsafe fn cu[A-Za-z0-9_]*' "$cudarc_src/src/driver/sys/mod.rs" | awk '{print $4}' \
        | sort -u | awk '{printf "int %s(void) { return 100; }\n", $1}' >"$link/cuda_stub.c"
    cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$link/libcuda.so.1" "$link/cuda_stub.c"
    ln -sf libcuda.so.1 "$link/libcuda.so"
fi

export PATH="$cuda_root/bin:$PATH"
export CUDA_ROOT="$cuda_root" CUDA_PATH="$cuda_root" CUDA_HOME="$cuda_root"
export CUDARC_CUDA_VERSION=13000
# Compressed fat binaries: candle-kernels links its GGUF/MoE kernels (unused by fantasyvln) as
# an sm_90 fatbin of 33 MB, most of the binary; `size` compression shrank one of its objects to
# 0.56x. nvcc reads this variable itself; candle's build script does not watch it, so it applies
# to a fresh target folder (or after `cargo clean -p candle-kernels`).
export NVCC_APPEND_FLAGS="${NVCC_APPEND_FLAGS:+$NVCC_APPEND_FLAGS }--compress-mode=size"
export LIBRARY_PATH="$link${LIBRARY_PATH:+:$LIBRARY_PATH}"
# candle-kernels' build (cudaforge) compiles its .cu files on half of the cores by default, one
# nvcc at a time on a 2-core machine: the cold kernel build is most of this script's time.
export CUDAFORGE_THREADS="${CUDAFORGE_THREADS:-$(nproc)}"
runtime_path="$link:$cuda_root/lib:$nccl_lib"

if [ "$mode" = "--env" ]; then
    echo "export PATH=\"$cuda_root/bin:\$PATH\" CUDA_ROOT=\"$cuda_root\" CUDA_PATH=\"$cuda_root\""
    echo "export CUDA_HOME=\"$cuda_root\" CUDARC_CUDA_VERSION=13000 CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP"
    echo "export LIBRARY_PATH=\"$link\${LIBRARY_PATH:+:\$LIBRARY_PATH}\""
    echo "# to run the binary on this CPU machine (the stub stands in for the driver):"
    echo "# export LD_LIBRARY_PATH=\"$runtime_path\""
    exit 0
fi

cd "$root"
nvcc --version | tail -2 >&2
# No debug info in this build (the workspace's release profile keeps line tables for profiling);
# the same profile for --check and the binary, so each reuses the other's compiled kernels.
export CARGO_PROFILE_RELEASE_DEBUG=0
if [ "$mode" = "--check" ]; then
    cargo check --release -p fantasyvln --features "$features" --all-targets
    exit 0
fi
[ "$mode" = "build" ] || { echo "error: unknown argument $mode (expected --env or --check)" >&2; exit 2; }

cargo build --release -p fantasyvln --features "$features"
target=${CARGO_TARGET_DIR:-$root/target}
mkdir -p "$out"
cp "$target/release/fantasyvln" "$out/fantasyvln"
strip "$out/fantasyvln"
xz -T2 -6 -k -f "$out/fantasyvln"
size=$(stat -c %s "$out/fantasyvln")
echo "== $out/fantasyvln: $((size / 1048576)) MiB stripped, $(( $(stat -c %s "$out/fantasyvln.xz") / 1048576 )) MiB as $out/fantasyvln.xz (features $features, sm_$CUDA_COMPUTE_CAP)" >&2
echo "   needs: $(readelf -d "$out/fantasyvln" | awk '/NEEDED/ {gsub(/[\[\]]/, "", $5); printf "%s ", $5}')" >&2
echo "   on this machine: LD_LIBRARY_PATH=$runtime_path $out/fantasyvln ..." >&2
