#!/usr/bin/env bash
# The GPU checks of fantasyvln in one run (under 8 minutes on one H100), one JSON of figures.
#
#   tools/gpu/check.sh [BINARY] [OUT_JSON]
#
# BINARY: a `--features cuda,nccl` build (tools/gpu/build.sh writes out/gpu/fantasyvln and
# out/gpu/fantasyvln.xz; either works). OUT_JSON: default $OUT/gpu_check.json when $OUT is set,
# else out/gpu/check.json. Run it from anywhere; it reads the repository's fixtures/.
#
# Steps, each under its own timeout; a step's failure is recorded in the JSON and the next one
# runs (the script exits 0 once the JSON is written; the JSON's "failed" lists what failed):
#   env            nvidia-smi, the shared libraries the binary needs, where they were found
#   check_f32      model check --device cuda on fixtures/qwen25vl_tiny (the CPU's f32 tolerance)
#   check_bf16     model check --device cuda --dtype bf16 (half-precision tolerance, top-5)
#   check_cpu      model check on the CPU (the reference the two above are read against)
#   bench_7b       model bench, Qwen2.5-VL-7B shapes, random init, bf16: 23 images at 448 px,
#                  ~2k text tokens, 5 actions per call -> APS, prefill, decode
#   train_bench_7b train bench, 7B, LoRA r32 on every LM linear + the 4112 new rows, bf16
#   train_cuda     20 iterations of the tiny preset on CUDA (f32) vs the same on the CPU
#   train_bf16     the same 20 iterations on CUDA with bf16 weights (f32 masters and losses)
#   nccl_world1    the CUDA run again through NCCL at world size 1 (FANTASYVLN_DIST_BACKEND=nccl)
#   torch_*        where torch + transformers (+ peft) import: the same 7B inference and LoRA
#                  step in PyTorch on the same GPU (tools/gpu/torch_anchor.py,
#                  tools/train_bench/bench_torch.py)
# Peak GPU memory of each step is sampled with nvidia-smi every 200 ms (whole-GPU used memory).
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
bin=${1:-$repo/out/gpu/fantasyvln}
out_json=${2:-${OUT:+$OUT/gpu_check.json}}
out_json=${out_json:-$repo/out/gpu/check.json}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$(dirname "$out_json")"
results="$work/results.jsonl"
: >"$results"
t_start=$(date +%s)
py=$(command -v python3 || command -v python || true)

# --- the binary ------------------------------------------------------------------------------
if [ ! -e "$bin" ] && [ -e "$bin.xz" ]; then bin="$bin.xz"; fi
case "$bin" in
*.xz) xz -dc "$bin" >"$work/fantasyvln" && chmod +x "$work/fantasyvln" && bin="$work/fantasyvln" ;;
esac

# --- libraries: the driver's libcuda, CUDA 13 user-space libraries and NCCL from the Python
# wheels that PyTorch cu130 installs (or a CUDA toolkit), never the link stub ----------------
libdirs=()
if [ -n "$py" ]; then
    while IFS= read -r d; do libdirs+=("$d"); done < <("$py" - <<'EOF' 2>/dev/null || true
import glob, site, sys
roots = set(site.getsitepackages() + [site.getusersitepackages()] + sys.path)
for r in sorted(roots):
    for pat in ("nvidia/cu13/lib", "nvidia/*/lib", "torch/lib"):
        for d in sorted(glob.glob(f"{r}/{pat}")):
            print(d)
EOF
    )
fi
for d in /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib; do
    [ -d "$d" ] && libdirs+=("$d")
done
if [ ${#libdirs[@]} -gt 0 ]; then
    extra=$(IFS=:; echo "${libdirs[*]}")
    export LD_LIBRARY_PATH="${LD_LIBRARY_PATH:+$LD_LIBRARY_PATH:}$extra"
fi

# --- helpers ---------------------------------------------------------------------------------
json_str() { # a string as JSON
    if [ -n "$py" ]; then "$py" -c 'import json,sys; print(json.dumps(sys.stdin.read()))'
    else sed -e 's/\\/\\\\/g' -e 's/"/\\"/g' -e 's/\t/ /g' | awk 'BEGIN{ORS="\\n"} {print}' | sed 's/^/"/; s/$/"/'; fi
}

peak_pid=""
peak_start() { # samples GPU memory used into $work/peak.$1
    : >"$work/peak.$1"
    if command -v nvidia-smi >/dev/null; then
        (while :; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i "${GPU_INDEX:-0}" \
            >>"$work/peak.$1" 2>/dev/null || true; sleep 0.2; done) &
        peak_pid=$!
    fi
}
peak_stop() { # prints the peak in MiB (or null)
    if [ -n "$peak_pid" ]; then kill "$peak_pid" 2>/dev/null || true; wait "$peak_pid" 2>/dev/null || true; peak_pid=""; fi
    sort -n "$work/peak.$1" 2>/dev/null | tail -1 | grep -E '^[0-9]+$' || echo null
}

# step NAME TIMEOUT_S CMD...: runs CMD with stdout+stderr to $work/NAME.log; records status,
# seconds, exit code, peak GPU memory and the log's tail. Never fails the script. The whole run
# keeps to CHECK_BUDGET seconds (default 450): a step's timeout is cut to what is left, and a
# step with under 15 s left is recorded as skipped.
budget=${CHECK_BUDGET:-450}
step() {
    local name=$1 limit=$2; shift 2
    local left=$(( budget - ($(date +%s) - t_start) ))
    if [ "$left" -lt 15 ]; then
        echo "== $name skipped: the ${budget}s budget is spent" >&2
        printf '{"step":"%s","status":"skipped","log_tail":"the %ss budget was spent"}\n' "$name" "$budget" >>"$results"
        return 0
    fi
    [ "$limit" -le "$left" ] || limit=$left
    echo "== $name (timeout ${limit}s): $*" >&2
    local t0 rc=0 status=ok
    # A shell function runs in a child bash (timeout runs programs only).
    if declare -F "$1" >/dev/null; then set -- bash -c '"$@"' _ "$@"; fi
    t0=$(date +%s.%N)
    peak_start "$name"
    timeout --kill-after=10 "$limit" "$@" >"$work/$name.log" 2>&1 || rc=$?
    local peak; peak=$(peak_stop "$name")
    local secs; secs=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { printf "%.3f", b - a }')
    if [ "$rc" = 124 ] || [ "$rc" = 137 ]; then status=timeout; elif [ "$rc" != 0 ]; then status=failed; fi
    echo "   $status (rc $rc, ${secs}s, peak ${peak} MiB)" >&2
    tail -c 3000 "$work/$name.log" | sed 's/^/   | /' >&2 || true
    printf '{"step":"%s","status":"%s","rc":%s,"seconds":%s,"peak_gpu_mib":%s,"log_tail":%s}\n' \
        "$name" "$status" "$rc" "$secs" "$peak" "$(tail -c 4000 "$work/$name.log" | json_str)" >>"$results"
}

# --- env -------------------------------------------------------------------------------------
env_info() {
    echo "binary: $bin"
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv || true
    echo "LD_LIBRARY_PATH=$LD_LIBRARY_PATH"
    ldd "$bin"
    ! ldd "$bin" | grep -q 'not found'
}
export -f env_info
export bin
step env 30 env_info
"$bin" --version >/dev/null 2>&1 || echo "warning: $bin does not start (see the env step)" >&2

# --- parity ----------------------------------------------------------------------------------
fix="$repo/fixtures/qwen25vl_tiny"
step check_f32 120 "$bin" model check --model-dir "$fix" --device cuda
step check_bf16 120 "$bin" model check --model-dir "$fix" --device cuda --dtype bf16
step check_cpu 120 "$bin" model check --model-dir "$fix" --device cpu

# --- tiny training: CUDA against the CPU -----------------------------------------------------
make_store() {
    "$bin" sim gen --out "$work/data" --scenes 1 --tasks-per-scene 2 --seed 4 --size 64 --preset small
    "$bin" prepare --data "$work/data" --split all --out "$work/samples" --annotator template \
        --vqvae "$repo/fixtures/var/vqvae.pth" --image-size 32 --var-schedule 1,2,3,4 --no-progress
}
train_cfg() { # NAME DEVICE DTYPE
    cat >"$work/$1.toml" <<EOF
[model]
preset = "tiny"
image_side = 28
dtype = "$3"

[data]
samples = "$work/samples"

[train]
out = "$work/run-$1"
steps = 20
batch_size = 2
lr = 1e-3
warmup_ratio = 0.0
checkpoint_every = 0
cot_every = 1
device = "$2"
EOF
    echo "$work/$1.toml"
}
export -f make_store
export work repo
step store 90 make_store
step train_cpu 120 "$bin" train --config "$(train_cfg cpu cpu f32)" --json
step train_cuda 90 "$bin" train --config "$(train_cfg cuda cuda f32)" --json
step train_bf16 90 "$bin" train --config "$(train_cfg bf16 cuda bf16)" --json
step nccl_world1 90 env WORLD_SIZE=1 RANK=0 LOCAL_RANK=0 MASTER_ADDR=127.0.0.1 MASTER_PORT=29650 \
    FANTASYVLN_DIST_BACKEND=nccl "$bin" train --config "$(train_cfg nccl cuda f32)" --json

# --- 7B inference and training speed ---------------------------------------------------------
cfg7b="$repo/tools/gpu/qwen25vl_7b"
step bench_7b 150 "$bin" model bench --config "$cfg7b" --random-init --dtype bf16 --device cuda \
    --images 23 --image-side 448 --text 1000 --new-tokens 5 --repeats 3 --json
step train_bench_7b 150 "$bin" train bench --config "$cfg7b" --device cuda --dtype bf16 \
    --seq 1024 --batch 1 --answer 64 --steps 5 --json

# --- PyTorch on the same GPU -----------------------------------------------------------------
if [ -n "$py" ] && "$py" -c 'import torch, transformers; assert torch.cuda.is_available()' 2>/dev/null; then
    step torch_infer_7b 150 "$py" "$repo/tools/gpu/torch_anchor.py" --config "$cfg7b/config.json" \
        --images 23 --image-side 448 --text 1000 --new-tokens 5 --repeats 3
    if "$py" -c 'import peft' 2>/dev/null; then
        step torch_train_7b 150 "$py" "$repo/tools/train_bench/bench_torch.py" \
            --config "$cfg7b/config.json" --seq 1024 --batch 1 --answer 64 --steps 5 --device cuda --dtype bf16
    fi
else
    echo '{"step":"torch","status":"skipped","log_tail":"torch with CUDA and transformers do not import here"}' >>"$results"
fi

# --- the JSON --------------------------------------------------------------------------------
total=$(( $(date +%s) - t_start ))
if [ -n "$py" ]; then
    "$py" - "$results" "$work" "$out_json" "$total" <<'EOF'
import json, re, sys
results, work, out, total = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
steps = [json.loads(l) for l in open(results) if l.strip()]
by = {s["step"]: s for s in steps}
fig = {}

def last_json(name):
    try:
        text = open(f"{work}/{name}.log").read()
    except OSError:
        return None
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{") and line.endswith("}"):
            try:
                return json.loads(line)
            except ValueError:
                pass
    try:  # a pretty-printed object at the end (train --json)
        return json.loads(text[text.rindex("\n{") + 1:])
    except ValueError:
        return None

def metrics(name):
    try:
        return [json.loads(l) for l in open(f"{work}/run-{name}/metrics.jsonl") if l.strip()]
    except OSError:
        return []

for name in ("bench_7b", "train_bench_7b", "torch_infer_7b", "torch_train_7b"):
    j = last_json(name)
    if j is not None:
        fig[name] = j
cpu = metrics("cpu")
# Stated tolerances: the first iteration's loss to 1e-4 relative (same weights, same batch:
# only the reduction order differs), every one of the 20 to 2e-2 (Adam's normalised steps let
# rounding differences grow), for f32 CUDA and for NCCL at world size 1 against the CPU.
for name, first_tol, all_tol in (("cuda", 1e-4, 2e-2), ("nccl", 1e-4, 2e-2), ("bf16", 5e-2, 1.5e-1)):
    run = metrics(name)
    if not cpu or not run:
        continue
    rel = [abs(a["loss"] - b["loss"]) / max(1.0, abs(a["loss"])) for a, b in zip(cpu, run)]
    ok = len(run) == len(cpu) == 20 and rel[0] <= first_tol and max(rel) <= all_tol
    fig[f"train_{name}_vs_cpu"] = {
        "iterations": len(run), "first_rel_diff": rel[0], "max_rel_diff": max(rel),
        "tolerance_first": first_tol, "tolerance_all": all_tol, "pass": ok,
        "loss_cpu": [a["loss"] for a in cpu], "loss": [b["loss"] for b in run],
        "samples_per_s": sum(b.get("samples_per_s", 0) for b in run) / len(run),
    }
    if name == "nccl" and metrics("cuda"):
        cu = metrics("cuda")
        fig["nccl_vs_cuda_max_rel_diff"] = max(
            abs(a["loss"] - b["loss"]) / max(1.0, abs(a["loss"])) for a, b in zip(cu, run))
failed = [s["step"] for s in steps if s.get("status") not in ("ok", "skipped")]
for k, v in fig.items():
    if isinstance(v, dict) and v.get("pass") is False:
        failed.append(k)
for name in ("check_f32", "check_bf16"):
    s = by.get(name)
    if s is not None:
        s["pass"] = s["status"] == "ok" and "PASS" in s.get("log_tail", "")
gpu = re.search(r"^(?!name)(.+?), (\d[\d.]*), (\d+) MiB$", by.get("env", {}).get("log_tail", ""), re.M)
doc = {
    "gpu": gpu.group(1) if gpu else None,
    "driver": gpu.group(2) if gpu else None,
    "gpu_memory_mib": int(gpu.group(3)) if gpu else None,
    "total_seconds": total,
    "failed": failed,
    "figures": fig,
    "steps": steps,
}
json.dump(doc, open(out, "w"), indent=1)
print(json.dumps({"gpu": doc["gpu"], "total_seconds": total, "failed": failed,
                  "figures": {k: v for k, v in fig.items() if k.endswith("7b")}}, indent=1))
EOF
else
    { echo '{"total_seconds":'"$total"',"steps":['; paste -sd, "$results"; echo ']}'; } >"$out_json"
fi
echo "wrote $out_json (${total}s)" >&2
