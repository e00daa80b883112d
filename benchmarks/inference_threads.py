"""One policy query (the frozen inference path `policy eval` and `policy serve` run) on 1 vs more torch threads,
alone and beside CPU-bound processes: why `policy eval --threads` defaults to 1.

    .venv/bin/python benchmarks/inference_threads.py [--preset cpu-small] [--threads 1,2] [--burners 0,2]

Each (threads, burners) setting runs in a fresh process: oneDNN builds its kernels for the thread count it first
sees, and switching the count inside one process re-creates them (a first version of this measurement, switching,
read 83 ms for one thread where a fresh process reads 29 ms). Burners are `python3 -c "while True: pass"` at nice
0, started before the measuring process and killed after it. Prints the median of --repeats queries after
--warmup ones, and each setting's ratio to one thread beside the same burners.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(preset: str, threads: int, repeats: int, warmup: int) -> float:
    """Median seconds of one Haptic-ACT query (batch 1, one camera, random weights) on `threads` threads."""
    import torch

    torch.set_num_threads(threads)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from policy_benchmark import inference_fns

    from policy.act.config import preset as make_preset

    query = inference_fns(make_preset(preset, haptic=True).model, torch.device("cpu"))["ours-optimised"]
    for _ in range(warmup):
        query()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        query()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _setting(args: argparse.Namespace, threads: int, burners: int) -> float:
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(burners)]
    try:
        out = subprocess.run([sys.executable, __file__, "--child", str(threads), "--preset", args.preset,
                              "--repeats", str(args.repeats), "--warmup", str(args.warmup)],
                             capture_output=True, text=True, check=True, cwd=ROOT, timeout=1800)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    return json.loads(out.stdout.splitlines()[-1])["seconds"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu-small")
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    p.add_argument("--burners", default="0,2", help="comma-separated numbers of CPU burners beside the query")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child is not None:
        print(json.dumps({"seconds": measure(args.preset, args.child, args.repeats, args.warmup)}))
        return
    threads = [int(t) for t in args.threads.split(",")]
    burners = [int(b) for b in args.burners.split(",")]
    print(f"{args.preset} Haptic-ACT, one query, median of {args.repeats} after {args.warmup}, a fresh process each")
    print("| burners | " + " | ".join(f"{t} thread{'s' * (t > 1)} [ms]" for t in threads) + " | ratio to 1 thread |")
    print("|---|" + "---|" * len(threads) + "---|")
    for b in burners:
        ms = {t: 1000 * _setting(args, t, b) for t in threads}
        base = ms.get(1, ms[threads[0]])
        ratios = ", ".join(f"{t}: {v / base:.2f}x" for t, v in ms.items())
        print(f"| {b} | " + " | ".join(f"{ms[t]:.1f}" for t in threads) + f" | {ratios} |", flush=True)


if __name__ == "__main__":
    main()
