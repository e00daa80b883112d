"""Fault-injection report: every scenario of scenarios/faults.py (the same ones the test suite runs,
plus the operator link's full delay x loss grid and the longer outages), printed as one table (markdown, for
docs/faults.md). Runs from the project's own install: it needs neither pytest nor tests/.

    .venv/bin/python benchmarks/faults.py            # everything (~3 min on a 2-core VM)
    .venv/bin/python benchmarks/faults.py --quick    # the grid corners and one of each other scenario (~2 min)
    .venv/bin/python benchmarks/faults.py --only udp # scenarios whose name contains "udp"
    .venv/bin/python benchmarks/faults.py --list     # the scenarios' names

Columns: tick rate [Hz]; the worst measured joint speed above that joint's limit [rad/s] (0 = never over) and
which joint; the worst command step / the safety filter's per-tick bound (<= 1 is safe); final tracking error of
the twin and of the measured robot [mm]; hold delay [ms] (silence -> hold / freeze, or time to drive after a
start or a restart); hands rejected / dropped as stale / lost; clutch re-anchors during the move; exceptions in
Zenoh callbacks; pass / fail with the failed expectations. Thresholds are the test suite's.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # this checkout's package, even from an install of another one

import teleserver  # noqa: F401  (MUJOCO_GL before mujoco)
from scenarios.harness import Metrics
from scenarios.faults import report_scenarios


def fmt(x: float, digits: int = 1) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def row(m: Metrics) -> str:
    over = "0" if m.over_speed_rad_s == 0 else f"{m.over_speed_rad_s:.2f} ({m.over_speed_joint})"
    verdict = "pass" if m.passed else "FAIL: " + "; ".join(m.failures)
    if m.slow:
        verdict += " (slow here: " + "; ".join(m.slow) + ")"
    return (f"| {m.scenario} | {fmt(m.tick_rate_hz, 0)} | {over} | {fmt(m.step_ratio, 3)} | {fmt(m.twin_err_mm, 2)} | "
            f"{fmt(m.measured_err_mm, 2)} | {fmt(m.hold_delay_ms, 0)} | {m.rejected} / {m.stale} / {m.lost} | "
            f"{m.reanchors} | {m.callback_errors} | {verdict} |")


HEADER = ("| scenario | tick Hz | over limit rad/s | step / bound | twin mm | robot mm | hold ms | rejected / stale / "
          "lost | re-anchors | callback errors | result |\n|---|---|---|---|---|---|---|---|---|---|---|")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="grid corners and one of each other scenario")
    p.add_argument("--only", default=None, help="run only scenarios whose name contains this text")
    p.add_argument("--list", action="store_true", help="print the scenarios' names and exit")
    p.add_argument("-v", "--verbose", action="store_true", help="show the server's warnings")
    args = p.parse_args(argv)
    if args.list:
        print("\n".join(s.name for s in report_scenarios(args.quick)))
        return 0
    logging.basicConfig(level=logging.WARNING if args.verbose else logging.ERROR)
    if not args.verbose:
        logging.getLogger("teleserver").setLevel(logging.ERROR)
    todo = [(s.name, s.run) for s in report_scenarios(args.quick) if args.only is None or args.only in s.name]
    t_all = time.monotonic()
    rows, notes = [], []
    for name, fn in todo:
        t0 = time.monotonic()
        try:
            with contextlib.redirect_stdout(sys.stderr):  # TeleClient prints its engage replies
                m = fn()
        except Exception as e:  # a scenario that cannot even run is a finding too
            m = Metrics(name, failures=[f"{type(e).__name__}: {e}"])
        m.scenario = name
        rows.append(row(m))
        notes.append(f"- {name}: {m.notes}" if m.notes else "")
        print(f"[{time.monotonic() - t0:5.1f} s] {rows[-1]}", file=sys.stderr, flush=True)
    failed = sum(1 for r in rows if "| FAIL" in r)
    print(f"\n{len(todo)} scenarios in {time.monotonic() - t_all:.0f} s: {len(todo) - failed} pass, {failed} fail\n")
    print(HEADER)
    print("\n".join(rows))
    print("\nNotes:")
    print("\n".join(n for n in notes if n))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
