#!/usr/bin/env bash
# Issue 19, item 3: one checkpoint scored three ways on the same held-out seeds, to tell what the live path costs
# a policy from what the simulation does:
#   live      `policy live-eval` through `teleserver serve` and `policy serve` (Zenoh, JPEG frames, a clock that
#             does not wait, 120 Hz interpolation, the safety filter);
#   lockstep  `policy eval` (the simulator waits for every forward pass), temporal ensembling as the server's;
#   latency   `policy eval` with the live path's timing as measured in this run's worker answers (--obs-delay-ms,
#             --query-hz 30, --camera-age-ms), in the same report as the live group.
# Run it on an otherwise idle machine (the live path races the wall clock):
#   scripts/live_vs_lockstep.sh CHECKPOINT [TASK] [EPISODES] [OUT]
# Environment: SEED (1000), PYTHON (.venv/bin/python). Cost here (2 cores, cpu-small ACT): ~4 min live for 20
# episodes, then ~5 min for the two lockstep groups side by side.
set -euo pipefail
cd "$(dirname "$0")/.."
CK=$1 TASK=${2:-pick_place} N=${3:-20} OUT=${4:-runs/live-vs-lockstep}
SEED=${SEED:-1000} PY=${PYTHON:-.venv/bin/python}
mkdir -p "$OUT"
"$PY" -m teleserver serve --no-viewer > "$OUT/server.log" 2>&1 &
server=$!
"$PY" -m policy.cli serve --checkpoint "$CK" --answers-out "$OUT/answers.jsonl" > "$OUT/worker.log" 2>&1 &
worker=$!
trap 'kill -TERM $worker $server 2>/dev/null || true' EXIT
up() {  # wait until "$@" succeeds, at most 120 s
    for _ in $(seq 120); do "$@" > /dev/null 2>&1 && return 0; sleep 1; done
    echo "$0: not ready in 120 s: $*" >&2
    exit 1
}
up "$PY" -m teleserver control status
up grep -Eq "chunks [1-9]" "$OUT/worker.log"  # the worker answers
"$PY" -m policy.cli live-eval -n "$N" --seed "$SEED" --task "$TASK" --name live --out "$OUT/live" \
    > "$OUT/live.log" 2>&1
kill -TERM $worker 2>/dev/null || true; wait $worker || true  # SIGTERM: a script's background job ignores SIGINT
kill -TERM $server 2>/dev/null || true; wait $server || true
# The live timing from the worker's answers: state -> chunk published, and how much older its frames were.
read -r delay_ms camera_ms < <("$PY" - "$OUT/answers.jsonl" <<'PY'
import json, sys
import numpy as np
rows = [json.loads(line) for line in open(sys.argv[1])]
pub = np.array([(r["published_ns"] - r["obs_t_ns"]) / 1e6 for r in rows])
cam = np.array([(r["obs_t_ns"] - min(r["frame_t_ns"].values())) / 1e6 for r in rows])
with open(sys.argv[1].replace(".jsonl", "-summary.txt"), "w") as f:
    for name, x in (("state -> chunk published [ms]", pub), ("frames older than the state [ms]", cam),
                    ("forward pass [ms]", np.array([r["query_ms"] for r in rows]))):
        f.write(f"{name}: p50 {np.median(x):.1f} p90 {np.percentile(x, 90):.1f} max {x.max():.1f} (n {len(x)})\n")
# + 4 ms: the server's wait for its next 120 Hz tick (uniform 0-8.3 ms) before the chunk's actions are used
print(round(float(np.median(pub)) + 4), round(float(np.median(cam))))
PY
)
cat "$OUT/answers-summary.txt"
echo "latency-aware lockstep: --obs-delay-ms $delay_ms --query-hz 30 --camera-age-ms $camera_ms"
common=(-n "$N" --seed "$SEED" --task "$TASK" --temporal-ensemble 0.01 --threads 1 --no-scripted --resume)
OMP_NUM_THREADS=1 "$PY" -m policy.cli eval "$CK" --names lockstep "${common[@]}" --out "$OUT/lockstep" \
    > "$OUT/lockstep.log" 2>&1 &
plain=$!
trap 'kill -TERM $plain 2>/dev/null || true' EXIT  # a failed latency-aware group stops the plain one too
OMP_NUM_THREADS=1 "$PY" -m policy.cli eval "$CK" --names latency-aware "${common[@]}" --obs-delay-ms "$delay_ms" \
    --query-hz 30 --camera-age-ms "$camera_ms" --live "$OUT/live/results.json" --out "$OUT/latency" \
    > "$OUT/latency.log" 2>&1
wait $plain
trap - EXIT
for report in "$OUT/lockstep/report.md" "$OUT/latency/report.md"; do  # the success rows (the live group in the second)
    sed -n '/^| group | success/,/^$/p' "$report" | tail -n +3
done
echo "reports: $OUT/lockstep/report.md $OUT/latency/report.md (with the live group)"
