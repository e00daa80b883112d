"""Fault-injection benchmark: every scenario of tests/test_faults_scenarios.py, the operator link's full
delay x loss grid, printed as one table (markdown, for docs/faults.md).

    .venv/bin/python benchmarks/faults.py            # everything (~4-5 min on a 2-core VM)
    .venv/bin/python benchmarks/faults.py --quick    # the grid corners and one of each other scenario (~2 min)
    .venv/bin/python benchmarks/faults.py --only udp # scenarios whose name contains "udp"

Columns: tick rate [Hz]; the worst measured joint speed above that joint's limit [rad/s] (0 = never over) and
which joint; the worst command step / the safety filter's per-tick bound (<= 1 is safe); final tracking error of
the twin and of the measured robot [mm]; hold delay [ms] (silence -> hold / freeze, or time to drive again after
a restart); hands rejected / dropped as stale / lost; clutch re-anchors during the move; exceptions in Zenoh
callbacks; pass / fail with the failed expectations. Thresholds are the test suite's.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
import time
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import teleserver  # noqa: E402,F401  (MUJOCO_GL before mujoco)
import test_faults_scenarios as sc  # noqa: E402

DELAYS = {"0ms": "0ms", "50ms+-10ms": "50ms+-10ms", "150ms+-40ms": "150ms+-40ms", "300ms+-60ms": "300ms+-60ms"}
LOSSES = {"0%": "", "5%": "loss=5%", "20%": "loss=20%"}


def link(delay: str, loss: str) -> str:
    return ",".join(p for p in (delay, loss) if p and p != "0ms")


def scenarios(quick: bool) -> list[tuple[str, Callable[[], sc.Metrics]]]:
    out: list[tuple[str, Callable[[], sc.Metrics]]] = []
    for dname, d in DELAYS.items():
        for lname, loss in LOSSES.items():
            if quick and (dname, lname) not in (("0ms", "0%"), ("300ms+-60ms", "20%"), ("150ms+-40ms", "5%")):
                continue
            name = f"operator {dname} loss {lname}"
            out.append((name, lambda n=name, lk=link(d, loss): sc.run_operator_link(n, lk, "shaper")))
    for lname, loss in LOSSES.items():
        if quick and lname != "5%":
            continue
        name = f"udp proxy 150ms+-40ms loss {lname} (both ways)"
        out.append((name, lambda n=name, lk=link("150ms+-40ms", loss): sc.run_operator_link(n, lk, "udp")))
    bursts = {"operator 50ms burst 5x1%": "50ms,burst=5x1%", "operator 50ms burst 20x1%": "50ms,burst=20x1%"}
    for name, lk in bursts.items():
        if not quick or "20x" in name:
            out.append((name, lambda n=name, lk=lk: sc.run_operator_link(n, lk, "shaper")))
    out += [
        ("udp proxy 20% loss from the start", udp_lossy_from_the_start),
        ("dup 20% + reorder 20%@40ms", sc.run_dup_reorder),
        ("fast fingers + 15 cm steps", sc.run_fast_hand),
        ("hand stream stops 1 s", sc.run_hand_stream_stops),
        ("partition 1 s (shaper)", sc.run_partition),
        ("udp blackhole 3 s", lambda: sc.run_udp_partition("udp blackhole 3 s", 3.0)),
        ("tcp connection cut while driving", sc.run_tcp_cut),
        ("garbage at the live server", sc.run_garbage),
        ("forged far-ahead seqs (10**12)", lambda: sc.run_garbage("forged far-ahead seqs (10**12)", 10**12)),
        ("second operator at 72 Hz", lambda: sc.run_second_operator("second operator at 72 Hz", 72.0)),
        ("second operator at 500 Hz", lambda: sc.run_second_operator("second operator at 500 Hz", 500.0)),
        ("non-holder hand right after each holder hand", sc.run_interleaved_operator),
        ("server restarts (same port)", sc.run_server_restart),
        ("client restarts (same id)", sc.run_client_restart),
        ("recorder ENOSPC + 20 viewer sessions churning",
         lambda: sc.run_recorder_failure_and_churn("recorder ENOSPC + 20 viewer sessions churning", 20)),
    ]
    if not quick:
        out.insert(-6, ("udp blackhole 12 s", lambda: sc.run_udp_partition("udp blackhole 12 s", 12.0)))
    return out


def udp_lossy_from_the_start() -> sc.Metrics:
    """A client that connects through a 20 %-loss UDP link from its first datagram (Zenoh's handshake and
    declarations included): how long until it drives (hold_delay_ms), and does it track?"""
    from teleserver.faults import ProxyProcess

    m = sc.Metrics("udp proxy 20% loss from the start")
    src = sc.MovableSource()
    with sc.rig(None, udp=True) as r:
        assert r.udp_port is not None
        with ProxyProcess("udp", r.udp_port, up="loss=20%", down="loss=20%") as px:
            t0 = time.monotonic()
            with sc.operator(sc.udp_client_transport(px.port), src):
                try:
                    sc.wait_for(lambda: r.server._following, timeout_s=45, what="the client driving")
                except AssertionError:
                    m.expect(False, "the client did not drive within 45 s")
                    return m
                m.hold_delay_ms = (time.monotonic() - t0) * 1e3
                m.notes = f"driving {m.hold_delay_ms / 1e3:.1f} s after start"
                sc.follow_move(r, src, m)
    return m


def fmt(x: float, digits: int = 1) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def row(m: sc.Metrics) -> str:
    over = "0" if m.over_speed_rad_s == 0 else f"{m.over_speed_rad_s:.2f} ({m.over_speed_joint})"
    verdict = "pass" if m.passed else "FAIL: " + "; ".join(m.failures)
    return (f"| {m.scenario} | {fmt(m.tick_rate_hz, 0)} | {over} | {fmt(m.step_ratio, 3)} | {fmt(m.twin_err_mm, 2)} | "
            f"{fmt(m.measured_err_mm, 2)} | {fmt(m.hold_delay_ms, 0)} | {m.rejected} / {m.stale} / {m.lost} | "
            f"{m.reanchors} | {m.callback_errors} | {verdict} |")


HEADER = ("| scenario | tick Hz | over limit rad/s | step / bound | twin mm | robot mm | hold ms | rejected / stale / "
          "lost | re-anchors | callback errors | result |\n|---|---|---|---|---|---|---|---|---|---|---|")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="grid corners and one of each other scenario")
    p.add_argument("--only", default=None, help="run only scenarios whose name contains this text")
    p.add_argument("-v", "--verbose", action="store_true", help="show the server's warnings")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.verbose else logging.ERROR)
    if not args.verbose:
        logging.getLogger("teleserver").setLevel(logging.ERROR)
    todo = [(n, f) for n, f in scenarios(args.quick) if args.only is None or args.only in n]
    t_all = time.monotonic()
    rows, notes = [], []
    for name, fn in todo:
        t0 = time.monotonic()
        try:
            with contextlib.redirect_stdout(sys.stderr):  # TeleClient prints its engage replies
                m = fn()
        except Exception as e:  # a scenario that cannot even run is a finding too
            m = sc.Metrics(name, failures=[f"{type(e).__name__}: {e}"])
        m.scenario = name
        rows.append(row(m))
        notes.append(f"- {name}: {m.notes}" if m.notes else "")
        print(f"[{time.monotonic() - t0:5.1f} s] {rows[-1]}", file=sys.stderr, flush=True)
    print(f"\n{len(todo)} scenarios in {time.monotonic() - t_all:.0f} s\n")
    print(HEADER)
    print("\n".join(rows))
    print("\nNotes:")
    print("\n".join(n for n in notes if n))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
