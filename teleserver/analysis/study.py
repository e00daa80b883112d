"""The demonstration study (the paper's Figure 5): fingertip force in the grasp phase by haptic condition and by
operator group, from recorded episodes (`teleserver analyze RECORDINGS... -o OUT`).

Per episode: the robot state's fingertip forces (N, FINGERS order, on the state's own clock), the grasp phase
(teleserver.analysis.grasp: first contact lasting `min_duration_s` to the release), and per finger the mean and
peak force inside it. The episode's metadata gives the condition (`haptic_feedback` on / off, written by the server),
the operator (`operator_id`) and the skill group (`operator_group`), and the label.

Groups and tests (Student's and Welch's two-sided t-tests, Cohen's d; one value per episode by default, so the
samples are independent): feedback off vs on (all operators, and within each group), and every pair of operator
groups. Episodes without a grasp are listed and left out; so are, from the condition comparisons, episodes whose
condition changed while recording or is unknown.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from teleserver.analysis.grasp import grasp_phase
from teleserver.analysis.report import image_link, markdown_table, write_report
from teleserver.analysis.stats import Comparison, Summary, compare, summarize
from teleserver.robot.inspire_hand import FINGERS

GROUP_ORDER = ("beginner", "intermediate", "expert")
CONDITIONS = ("off", "on")  # comparisons are on vs off: diff = on - off, rel_diff < 0 = less force with feedback
ALL = "all fingers"  # the mean over the five fingers of an episode


class StudyError(ValueError):
    """Nothing to analyse (no readable episode, no grasp), with the reason."""


@dataclass(frozen=True)
class AnalysisConfig:
    contact_threshold_n: float = 0.05  # total fingertip force above which the hand is in contact [N]
    min_duration_s: float = 0.2  # the grasp starts at the first contact lasting this long [s]
    labels: tuple[str, ...] | None = None  # episode labels to keep (None: all)
    per: Literal["episode", "sample"] = "episode"  # unit of the tests

    def __post_init__(self) -> None:
        if not (math.isfinite(self.contact_threshold_n) and self.contact_threshold_n >= 0):
            raise ValueError(f"contact_threshold_n must be >= 0, got {self.contact_threshold_n}")
        if not (math.isfinite(self.min_duration_s) and self.min_duration_s >= 0):
            raise ValueError(f"min_duration_s must be >= 0, got {self.min_duration_s}")
        if self.per not in ("episode", "sample"):
            raise ValueError(f"per must be 'episode' or 'sample', got {self.per!r}")


@dataclass
class Episode:
    """One recorded episode's forces and what the analysis found in it."""

    path: Path
    episode_id: str
    operator_id: str
    operator_group: str
    haptic_feedback: str  # "on" | "off" | "unknown"
    label: str
    condition_changed: bool  # the feedback switch flipped while recording
    t_s: np.ndarray  # (T,) s from the first state
    forces_n: np.ndarray  # (T, 5) N
    phase: tuple[int, int] | None = None
    mean_n: np.ndarray = field(default_factory=lambda: np.full(len(FINGERS), np.nan))  # (5,) in the grasp
    peak_n: np.ndarray = field(default_factory=lambda: np.full(len(FINGERS), np.nan))  # (5,)

    @property
    def grasp_s(self) -> float:
        if self.phase is None:
            return 0.0
        s, e = self.phase
        return float(self.t_s[e - 1] - self.t_s[s])

    @property
    def grasp_samples(self) -> np.ndarray:
        """(k, 5) forces inside the grasp phase."""
        if self.phase is None:
            return np.zeros((0, len(FINGERS)))
        return self.forces_n[self.phase[0]:self.phase[1]]

    def to_dict(self) -> dict:
        return {"path": str(self.path), "episode_id": self.episode_id, "operator_id": self.operator_id,
                "operator_group": self.operator_group, "haptic_feedback": self.haptic_feedback, "label": self.label,
                "condition_changed": self.condition_changed, "grasp": self.phase is not None,
                "grasp_s": self.grasp_s, "mean_n": dict(zip(FINGERS, self.mean_n.tolist())),
                "peak_n": dict(zip(FINGERS, self.peak_n.tolist()))}


def load_episode(path: str | Path, config: AnalysisConfig = AnalysisConfig()) -> Episode:
    """Read one recording's forces and metadata and segment its grasp (ValueError if it has no robot state)."""
    from teleserver.recording.reader import read_recording

    rec = read_recording(path, topics={"/robot/state", "/episode/events"})
    states = rec.topic("/robot/state")
    if not states:
        raise ValueError(f"{path}: no /robot/state messages")
    forces = np.array([m.data["fingertip_forces"] for m in states], dtype=float)
    t_ns = np.array([m.data["state_t_ns"] for m in states], dtype=np.int64)
    order = np.argsort(t_ns, kind="stable")  # the state's clock, whatever the file order
    forces, t_ns = forces[order], t_ns[order]
    if forces.ndim != 2 or forces.shape[1] != len(FINGERS):
        raise ValueError(f"{path}: fingertip_forces of shape {forces.shape[1:]}, expected ({len(FINGERS)},)")
    meta = rec.metadata.get("episode", {})
    events = [m.data for m in rec.topic("/episode/events")]
    label = rec.metadata.get("episode_end", {}).get("label") or next(
        (e.get("label") for e in reversed(events) if e.get("label")), "unknown")
    condition = meta.get("haptic_feedback", "unknown") or "unknown"
    changed = any(e.get("event") == "haptics" for e in events)
    ep = Episode(Path(path), meta.get("episode_id", Path(path).stem), meta.get("operator_id", ""),
                 meta.get("operator_group", "") or "unknown", condition, label, changed,
                 (t_ns - t_ns[0]) / 1e9, forces)
    ep.phase = grasp_phase(forces, ep.t_s, config.contact_threshold_n, config.min_duration_s)
    if ep.phase is not None:
        g = ep.grasp_samples
        ep.mean_n, ep.peak_n = g.mean(axis=0), g.max(axis=0)
    return ep


def find_recordings(paths: Sequence[str | Path]) -> list[Path]:
    """The .mcap files among `paths` (folders searched recursively), sorted, without duplicates."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(q for q in p.rglob("*.mcap") if q.is_file())
        elif p.is_file():
            out.append(p)
        else:
            raise StudyError(f"{p}: no such file or folder")
    seen: set[Path] = set()
    return [p for p in out if not (p.resolve() in seen or seen.add(p.resolve()))]


@dataclass
class StudyResult:
    episodes: list[Episode]
    skipped: list[tuple[str, str]]  # (path, why) unreadable or filtered
    summaries: dict[str, dict[str, Summary]]  # "condition:on" / "group:expert" / "group×condition" -> finger -> S
    comparisons: dict[str, list[Comparison]]  # "condition" / "group:expert vs beginner" ... -> 5 fingers + all
    values: dict[str, np.ndarray]  # group key -> (n, 5) values the tests used

    def comparison(self, key: str, finger: str = ALL) -> Comparison:
        names = [*FINGERS, ALL]
        return self.comparisons[key][names.index(finger)]


def _values(eps: list[Episode], per: str) -> np.ndarray:
    if per == "sample":
        return np.concatenate([e.grasp_samples for e in eps]) if eps else np.zeros((0, len(FINGERS)))
    return np.array([e.mean_n for e in eps]).reshape(-1, len(FINGERS))


def _ordered_groups(names: set[str]) -> list[str]:
    return [g for g in GROUP_ORDER if g in names] + sorted(names - set(GROUP_ORDER))


def _compare_all(a_name: str, a: np.ndarray, b_name: str, b: np.ndarray) -> list[Comparison]:
    """Per finger, then the all-finger mean (per row)."""
    out = [compare(a_name, a[:, i], b_name, b[:, i]) for i in range(len(FINGERS))]
    out.append(compare(a_name, a.mean(axis=1) if len(a) else a[:, 0], b_name, b.mean(axis=1) if len(b) else b[:, 0]))
    return out


def analyze(episodes: list[Episode], config: AnalysisConfig = AnalysisConfig(),
            skipped: list[tuple[str, str]] | None = None) -> StudyResult:
    skipped = list(skipped or [])
    kept = []
    for e in episodes:
        if config.labels is not None and e.label not in config.labels:
            skipped.append((str(e.path), f"label {e.label} not in {list(config.labels)}"))
        elif e.phase is None:
            skipped.append((str(e.path), "no grasp (no sustained contact)"))
        else:
            kept.append(e)
    values: dict[str, np.ndarray] = {}
    by_cond = {c: [e for e in kept if e.haptic_feedback == c and not e.condition_changed] for c in CONDITIONS}
    groups = _ordered_groups({e.operator_group for e in kept})
    for c in CONDITIONS:
        values[f"condition:{c}"] = _values(by_cond[c], config.per)
    for g in groups:
        values[f"group:{g}"] = _values([e for e in kept if e.operator_group == g], config.per)
        for c in CONDITIONS:
            values[f"{g}:{c}"] = _values([e for e in by_cond[c] if e.operator_group == g], config.per)
    summaries = {k: {**{f: summarize(v[:, i]) for i, f in enumerate(FINGERS)},
                     ALL: summarize(v.mean(axis=1) if len(v) else [])} for k, v in values.items()}
    comps: dict[str, list[Comparison]] = {}
    if all(len(values[f"condition:{c}"]) for c in CONDITIONS):
        comps["condition"] = _compare_all("feedback off", values["condition:off"], "feedback on",
                                          values["condition:on"])
    for g in groups:
        if all(len(values[f"{g}:{c}"]) for c in CONDITIONS):
            comps[f"condition within {g}"] = _compare_all(f"{g} off", values[f"{g}:off"], f"{g} on",
                                                          values[f"{g}:on"])
    for a, b in combinations(groups, 2):
        comps[f"group {b} vs {a}"] = _compare_all(a, values[f"group:{a}"], b, values[f"group:{b}"])
    return StudyResult(episodes, skipped, summaries, comps, values)


def load_all(paths: Sequence[str | Path], config: AnalysisConfig = AnalysisConfig()
             ) -> tuple[list[Episode], list[tuple[str, str]]]:
    """Every readable episode among `paths`; unreadable ones are listed with the reason, never fatal."""
    episodes, skipped = [], []
    for p in find_recordings(paths):
        try:
            episodes.append(load_episode(p, config))
        except Exception as e:  # one bad file must not stop the study
            skipped.append((str(p), f"{type(e).__name__}: {e}"))
    return episodes, skipped


# -- the report ------------------------------------------------------------------------------------------------
def _comparison_rows(comps: list[Comparison]) -> list[list]:
    rows = []
    for name, c in zip([*FINGERS, ALL], comps):
        rows.append([name, c.n_a, c.n_b, c.mean_a, c.mean_b, 100 * c.rel_diff, c.t_student, c.p_student,
                     c.t_welch, c.p_welch, c.cohen_d, c.marks()])
    return rows


_COMP_HEADER = ["finger", "n a", "n b", "mean a [N]", "mean b [N]", "b vs a [%]", "t (Student)", "p (Student)",
                "t (Welch)", "p (Welch)", "Cohen's d", "sig."]


def _summary_rows(result: StudyResult, keys: list[str]) -> list[list]:
    rows = []
    for k in keys:
        s = result.summaries[k]
        rows.append([k.split(":", 1)[-1] if k.startswith(("condition:", "group:")) else k, s[ALL].n,
                     *(f"{s[f].mean:.2f} ± {s[f].std:.2f}" for f in FINGERS),
                     f"{s[ALL].mean:.2f} ± {s[ALL].std:.2f}", s[ALL].std / s[ALL].mean if s[ALL].mean else float("nan")])
    return rows


def write_study_report(result: StudyResult, out_dir: str | Path, config: AnalysisConfig,
                       commands: list[str]) -> tuple[Path, Path]:
    from teleserver.analysis import plots

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    unit = "per-episode mean force in the grasp" if config.per == "episode" else "every force sample in the grasp"
    sections: list[tuple[str, str]] = []
    sections.append(("Method", (
        f"Grasp phase: from the first contact (total fingertip force > {config.contact_threshold_n:g} N) lasting "
        f">= {config.min_duration_s:g} s to the release (the last sample in contact). Values: {unit}, per finger "
        "(thumb, index, middle, ring, pinky) and the mean over the fingers. Tests: two-sided Student's (equal "
        "variances) and Welch's t-tests; Cohen's d with the pooled sd; marks *** p < 0.001, ** < 0.01, * < 0.05 "
        "(Student's p). 'b vs a' = (mean b - mean a) / mean a.")))
    ep_rows = [[e.episode_id, e.operator_id, e.operator_group, e.haptic_feedback + (" (changed)" if e.condition_changed
                                                                                   else ""), e.label,
                "yes" if e.phase else "no", e.grasp_s, *e.mean_n] for e in result.episodes]
    sections.append(("Episodes", markdown_table(
        ["episode", "operator", "group", "feedback", "label", "grasp", "grasp [s]",
         *(f"{f} [N]" for f in FINGERS)], ep_rows) + (
        "\nLeft out:\n\n" + "\n".join(f"- `{p}`: {why}" for p, why in result.skipped) + "\n"
        if result.skipped else "")))
    cond_keys = [f"condition:{c}" for c in CONDITIONS if len(result.values[f"condition:{c}"])]
    group_keys = [k for k in result.values if k.startswith("group:")]
    cross_keys = [k for k in result.values if not k.startswith(("group:", "condition:")) and len(result.values[k])]
    header = ["group", "n", *(f"{f} mean ± sd [N]" for f in FINGERS), "all fingers [N]", "CV (all)"]
    sections.append(("Summary", "By haptic condition:\n\n" + markdown_table(header, _summary_rows(result, cond_keys))
                     + "\nBy operator group:\n\n" + markdown_table(header, _summary_rows(result, group_keys))
                     + "\nBy group and condition:\n\n" + markdown_table(header,
                                                                        _summary_rows(result, cross_keys))))
    for key, comps in result.comparisons.items():
        a, b = comps[0].a, comps[0].b
        sections.append((f"Comparison: {key} (a = {a}, b = {b})", markdown_table(_COMP_HEADER,
                                                                                _comparison_rows(comps))))
    figs = []
    if "condition" in result.comparisons:
        g = {"feedback off": result.values["condition:off"], "feedback on": result.values["condition:on"]}
        cmp = {("feedback off", "feedback on"): result.comparisons["condition"][:len(FINGERS)]}
        figs.append(plots.box_plot_per_finger(g, out / "box_by_condition.png", "Grasp force by haptic condition",
                                              comparisons=cmp))
        figs.append(plots.bar_chart(g, out / "bar_by_condition.png", "Mean grasp force by haptic condition",
                                    comparisons=cmp))
    groups = [k.split(":", 1)[1] for k in group_keys]
    if len(groups) >= 2:
        g = {n: result.values[f"group:{n}"] for n in groups}
        cmp = {(a, b): result.comparisons[f"group {b} vs {a}"][:len(FINGERS)] for a, b in combinations(groups, 2)}
        figs.append(plots.box_plot_per_finger(g, out / "box_by_group.png", "Grasp force by operator group",
                                              comparisons=cmp))
        figs.append(plots.bar_chart(g, out / "bar_by_group.png", "Mean grasp force by operator group",
                                    comparisons=cmp))
    if cross_keys:
        g = {k.replace(":", " feedback "): result.values[k] for k in cross_keys}
        cmp = {}
        for grp in groups:
            a, b = f"{grp} feedback off", f"{grp} feedback on"
            if a in g and b in g:
                cmp[(a, b)] = result.comparisons[f"condition within {grp}"][:len(FINGERS)]
        figs.append(plots.box_plot_per_finger(g, out / "box_by_group_and_condition.png",
                                              "Grasp force by operator group and haptic condition", comparisons=cmp))
    curves: dict[str, list[np.ndarray]] = {}
    dts = []
    for e in result.episodes:
        if e.phase is not None and not e.condition_changed and e.haptic_feedback in CONDITIONS:
            curves.setdefault(f"feedback {e.haptic_feedback}", []).append(e.grasp_samples)
            dts.append(float(np.median(np.diff(e.t_s))) if len(e.t_s) > 1 else 1 / 30)
    if curves:
        figs.append(plots.mean_force_curves(dict(sorted(curves.items())), out / "curves_by_condition.png",
                                            dt_s=float(np.median(dts)) or 1 / 30,
                                            title="Mean fingertip force over the grasp"))
    sections.append(("Figures", "\n\n".join(image_link(f, out) for f in figs) + "\n"))
    data = {"config": {"contact_threshold_n": config.contact_threshold_n, "min_duration_s": config.min_duration_s,
                       "labels": config.labels, "per": config.per},
            "fingers": list(FINGERS), "episodes": [e.to_dict() for e in result.episodes],
            "skipped": [{"path": p, "why": w} for p, w in result.skipped],
            "summaries": {k: {f: s.to_dict() for f, s in v.items()} for k, v in result.summaries.items()},
            "comparisons": {k: {f: c.to_dict() for f, c in zip([*FINGERS, ALL], v)}
                            for k, v in result.comparisons.items()},
            "figures": [f.name for f in figs]}
    return write_report(out, "Demonstration study: fingertip force by haptic condition and operator group",
                        sections, data, commands)


def analyze_main(paths: Sequence[str | Path], out_dir: str | Path, config: AnalysisConfig,
                 argv: Sequence[str] | None = None) -> int:
    """`teleserver analyze`: load, analyse, write the report, print a short summary."""
    import shlex

    episodes, skipped = load_all(paths, config)
    if not episodes:
        raise StudyError("no readable episode among " + ", ".join(map(str, paths))
                         + "".join(f"\n  {p}: {w}" for p, w in skipped))
    result = analyze(episodes, config, skipped)
    if not any(e.phase is not None for e in episodes):
        raise StudyError(f"none of the {len(episodes)} episodes has a grasp phase (try a lower --contact-threshold)")
    cmd = "teleserver " + " ".join(shlex.quote(a) for a in (argv or [])[1:]) if argv else "teleserver analyze"
    md, js = write_study_report(result, out_dir, config, [cmd])
    used = len(episodes) - sum(1 for p, _ in skipped if p in {str(e.path) for e in episodes})
    print(f"analyze: {len(episodes)} episodes read, {used} with a grasp used, {len(skipped)} left out")
    if "condition" in result.comparisons:
        c = result.comparison("condition")
        print(f"analyze: mean grasp force, feedback off {c.mean_a:.3f} N (n={c.n_a}) vs on {c.mean_b:.3f} N "
              f"(n={c.n_b}): {100 * c.rel_diff:+.1f} %, Student p={c.p_student:.3g}, Welch p={c.p_welch:.3g}, "
              f"d={c.cohen_d:.2f} {c.marks()}")
    print(f"analyze: wrote {md} and {js.name}")
    json.loads(js.read_text())  # the report is valid JSON (allow_nan=False wrote it)
    return 0
