#!/usr/bin/env bash
# The README's Engine speed table: every row's fantasyvln command, then its PyTorch command, in
# ROUNDS interleaved rounds on an otherwise idle machine. Prints one line per command and round;
# the ratio per round is PyTorch's time over ours (or our rate over PyTorch's).
#
#   tools/bench_rounds.sh FANTASYVLN PYTHON VAR_REPO OFFICIAL_PTH [ROUNDS]
#
# FANTASYVLN: a release binary (`cargo build --release`, target/release/fantasyvln). PYTHON: an
# interpreter with the pinned requirements of tools/train_bench, tools/qwen25vl_fixtures and
# tools/var_fixtures. VAR_REPO: a checkout of FoundationVision/VAR. OFFICIAL_PTH: a VQVAE at the
# official width with random weights, written once by
# `PYTHON tools/var_fixtures/bench_torch.py --var-repo VAR_REPO --vqvae OFFICIAL_PTH --save-random-official`.
set -euo pipefail
FV=$1; PY=$2; VAR_REPO=$3; OFFICIAL=$4; ROUNDS=${5:-6}
cd "$(dirname "$0")/.."
for round in $(seq 1 "$ROUNDS"); do
  echo "=== round $round $(uptime)"
  for L in 330 800; do
    echo "train $L ours: $("$FV" train bench --preset tiny --seq "$L" --batch 8 --answer 12 --steps 6 --threads 2 --json | grep -o '"step_ms":[0-9.]*')"
    echo "train $L torch: $("$PY" tools/train_bench/bench_torch.py --config crates/umcot/src/presets/tiny.json --vocab 1024 --seq "$L" --batch 8 --answer 12 --steps 6 --threads 2 2>&1 | tail -1 | grep -o '"step_ms": [0-9.]*')"
  done
  echo "model ours (vision, prefill, generate): $(RAYON_NUM_THREADS=2 "$FV" model bench --config fixtures/bench_small --random-init 2>&1 | grep -E "vision enc|prefill|generate" | grep -o "[0-9.]* ms" | sed -n '1p;3p;4p' | tr '\n' ' ')"
  echo "model torch (vision, per image, prefill, generate): $("$PY" tools/qwen25vl_fixtures/bench_torch.py --config fixtures/bench_small/config.json --threads 2 2>&1 | grep -E "vision|prefill|generate" | grep -o "[0-9.]* ms" | tr '\n' ' ')"
  echo "var ours (official 1, 2 threads): $("$FV" var bench --vqvae "$OFFICIAL" --images 2 --batch 2 2>&1 | grep -o "[0-9.]* images/s" | tr '\n' ' ') domain: $("$FV" var bench --vqvae assets/var_domain/vqvae.safetensors --images 16 --batch 8 2>&1 | grep -o "[0-9.]* images/s" | tr '\n' ' ')"
  echo "var torch (official 1, 2 threads): $("$PY" tools/var_fixtures/bench_torch.py --var-repo "$VAR_REPO" --vqvae "$OFFICIAL" --images 2 --batch 2 --threads 1,2 2>&1 | grep -o '"images_per_s": [0-9.]*' | tr '\n' ' ') domain: $("$PY" tools/var_fixtures/bench_torch.py --var-repo "$VAR_REPO" --vqvae assets/var_domain/vqvae.safetensors --images 16 --batch 8 --threads 1,2 2>&1 | grep -o '"images_per_s": [0-9.]*' | tr '\n' ' ')"
done
echo "=== end $(uptime)"
