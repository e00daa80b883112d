#!/usr/bin/env bash
# The paper's configuration on one GPU in about 10 minutes (issue 19, item 5): scripted demonstrations of TASK
# collected in parallel processes, ACT and Haptic-ACT trained with the paper preset (--device cuda), evaluated on
# held-out seeds, and the report copied to docs/results/gpu-paper-TASK/ (checkpoints stay in WORK).
#
#   scripts/gpu_study.sh                 # on the GPU machine (16 cores: 14 collection processes)
#   scripts/gpu_study.sh --dry-run       # anywhere: the same steps on the CPU with the tiny budget (~5 min here)
#
# Environment overrides: TASK (fragile), EPOCHS (400), SEEDS (0), EPISODES (25), DEMOS (50), WORKERS (14),
# WORK (runs/gpu-paper-TASK), PYTHON (.venv/bin/python). Run it again after an interruption: it resumes.
# The time split is an estimate, not a measurement (no GPU has run it yet): collection ~1 min, training
# 2 x EPOCHS x ceil(45 / 8) steps (400 epochs: ~2.3 k steps per model), evaluation 3 x EPISODES rollouts at the
# render + forward-pass rate of the machine. Lower EPOCHS / EPISODES if the first run shows it will not fit.
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${TASK:-fragile}
PYTHON=${PYTHON:-.venv/bin/python}
if [[ "${1:-}" == "--dry-run" ]]; then
    WORK=${WORK:-$(mktemp -d)/gpu-study-dry-run}
    OUT=${OUT:-$WORK/results}
    exec env OMP_NUM_THREADS=1 nice -n 19 "$PYTHON" -m policy.cli study --task "$TASK" --budget tiny \
        --preset paper --image-size 48x64 --device cpu --collect-workers 2 --out "$WORK"
fi
WORK=${WORK:-runs/gpu-paper-$TASK}
OUT=docs/results/gpu-paper-$TASK
start=$(date +%s)
OMP_NUM_THREADS=1 "$PYTHON" -m policy.cli study --task "$TASK" --preset paper --device cuda --threads 1 \
    --demos "${DEMOS:-50}" --train-seeds "${SEEDS:-0}" --epochs "${EPOCHS:-400}" -n "${EPISODES:-25}" \
    --collect-workers "${WORKERS:-14}" --out "$WORK"
mkdir -p "$OUT"
cp "$WORK"/report/*.md "$WORK"/report/*.json "$WORK"/report/*.png "$WORK"/study.json "$WORK"/cost.json "$OUT"/
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/gpu.txt" 2>/dev/null || true
echo "$(( $(date +%s) - start )) s in all" | tee -a "$OUT/gpu.txt"
