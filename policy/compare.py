"""Success rates of groups from different reports, compared (`policy compare`).

A study's report compares the groups it evaluated; a remedy evaluated in a study of its own (a new Haptic-ACT
trained with force dropout or on noise-injected demonstrations, on the same held-out seeds) is compared with the
first study's groups here, from the report.json files alone: the same statistics as `policy eval`'s (Wilson 95 %
intervals, Fisher's exact test, the exact test stratified by evaluation seed over the seeds both groups ran), so a
number quoted across studies in docs/results is one command away from its data.

A group is named `REPORT.json:GROUP` (the group's name in that report; `policy eval`'s and `policy study`'s
report.json). Groups of different task variants are refused: their success rates answer different questions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path

from teleserver.analysis.report import markdown_table, rounded_floats
from teleserver.analysis.stats import RateComparison, compare_rates, significance_marks, wilson


@dataclass(frozen=True)
class ReportGroup:
    """One group of a report.json: per episode its evaluation seed, outcome, events and drawn task."""

    label: str  # how the comparison names it
    path: Path
    name: str  # its name in the report
    variant: str
    seeds: list[int]
    outcomes: list[bool]
    events: list[dict]
    tasks: list[dict] = field(default_factory=list)  # per episode: the seed's draws (limit, mass, ...); may be empty
    task: dict = field(default_factory=dict)  # the report's task configuration (steps, fps, the limits' ranges)
    members: tuple[str, ...] = ()  # a pooled group: the groups (training seeds) it pools
    pooled_in: str = ""  # a training seed's group: the pooled group it is part of

    @property
    def successes(self) -> int:
        return sum(self.outcomes)

    def count(self, event: str) -> int | None:
        """Episodes in which `event` happened; None when an episode does not record it (older rollouts)."""
        if any(event not in e for e in self.events):
            return None
        return sum(e[event] is not None for e in self.events)

    def by_seed(self) -> dict[int, tuple[int, int]]:
        out: dict[int, tuple[int, int]] = {}
        for seed, ok in zip(self.seeds, self.outcomes):
            s, n = out.get(seed, (0, 0))
            out[seed] = (s + bool(ok), n + 1)
        return out

    def task_of_seed(self) -> dict[int, dict]:
        """Evaluation seed -> what it drew (the first episode of the seed; every episode of a seed draws alike)."""
        out: dict[int, dict] = {}
        for seed, t in zip(self.seeds, self.tasks):
            out.setdefault(seed, t)
        return out


def parse_spec(spec: str) -> tuple[Path, str]:
    """'PATH:GROUP' -> (PATH, GROUP); the group is after the last colon."""
    path, sep, group = spec.rpartition(":")
    if not sep or not path or not group:
        raise ValueError(f"{spec!r}: expected REPORT.json:GROUP")
    return Path(path), group


def _list_of(g: dict, key: str, kind: type, where: str) -> list:
    v = g.get(key)
    if v is None:
        return []
    if not isinstance(v, list) or not all(isinstance(x, kind) and not (kind is int and isinstance(x, bool))
                                          for x in v):
        raise ValueError(f"{where}: `{key}` is not a list of {kind.__name__}")
    return v


def load_group(spec: str, label: str | None = None) -> ReportGroup:
    """The group `spec` ('REPORT.json:GROUP') names. Raises ValueError naming what is missing or malformed."""
    path, name = parse_spec(spec)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))["data"]
        names = [g["name"] for g in data["groups"]]
    except OSError as e:  # missing, a folder, unreadable
        raise ValueError(f"{path}: {e.strerror or e}") from None
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a `policy eval` report.json ({e})") from None
    if name not in names:
        raise ValueError(f"{path} has no group {name!r}; it has {', '.join(map(str, names))}")
    if names.count(name) > 1:  # (`policy eval` of two checkpoints without --names) which one is meant is a guess
        raise ValueError(f"{path}: {names.count(name)} groups are named {name!r}; the name is ambiguous")
    g, where = data["groups"][names.index(name)], f"{path}:{name}"
    if not isinstance(g, dict) or not isinstance(data.get("task") or {}, dict):
        raise ValueError(f"{where}: not a `policy eval` report.json group")
    seeds, outcomes = _list_of(g, "seeds", int, where), _list_of(g, "outcomes", bool, where)
    events, tasks = _list_of(g, "events", dict, where), _list_of(g, "tasks", dict, where)
    members = _list_of(g, "members", str, where)
    if not outcomes or len(outcomes) != len(seeds) or len(events) != len(seeds):
        raise ValueError(f"{where} records no per-episode outcomes (a report written before they were kept)")
    if tasks and len(tasks) != len(seeds):
        raise ValueError(f"{where}: {len(tasks)} tasks for {len(seeds)} episodes")
    successes, episodes = g.get("successes"), g.get("episodes")
    if (not isinstance(successes, int) or not isinstance(episodes, int) or sum(outcomes) != successes
            or len(outcomes) != episodes):
        raise ValueError(f"{where}: its outcomes disagree with its success count")
    variants = {t.get("variant", "pick_place") for t in tasks} or {(data.get("task") or {}).get("variant",
                                                                                                "pick_place")}
    if len(variants) != 1:
        raise ValueError(f"{where} mixes task variants {sorted(map(str, variants))}")
    pooled_in = g.get("pooled_in") or ""
    return ReportGroup(label or name, path, name, str(variants.pop()), seeds, outcomes, events, tasks,
                       dict(data.get("task") or {}), tuple(members), pooled_in if isinstance(pooled_in, str) else "")


def _same_samples(a: ReportGroup, b: ReportGroup) -> str | None:
    """Why a and b are not independent samples (the same group twice, or a pool and one of its members)."""
    if a.path.resolve() != b.path.resolve():
        return None
    if a.name == b.name:
        return f"{a.label} and {b.label} are the same group ({a.path}:{a.name})"
    if a.name in b.members or b.pooled_in == a.name or b.name in a.members or a.pooled_in == b.name:
        return f"{a.label} and {b.label}: one pools the other's episodes ({a.path}); compare pooled groups, or " \
               "training seeds with each other"
    return None


def _differing_keys(x: dict, y: dict) -> list[str]:
    """The keys both record with different values (a newer report may record a key an older one did not:
    strike_force_n, a reporting threshold)."""
    return sorted(k for k in x.keys() & y.keys() if x[k] != y[k])


def unshared_task_keys(groups: list[ReportGroup]) -> list[str]:
    """Task configuration keys some of the groups' reports record and others do not (not compared)."""
    recorded = [set(g.task) for g in groups if g.task]
    return sorted(set.union(*recorded) - set.intersection(*recorded)) if recorded else []


def _task_mismatch(a: ReportGroup, b: ReportGroup) -> str | None:
    """Why a's and b's episodes of one seed are not the same task (the stratified test pairs them by seed)."""
    if keys := _differing_keys(a.task, b.task):
        return f"{a.label} and {b.label} ran different task configurations (they differ in {', '.join(keys)})"
    ta, tb = a.task_of_seed(), b.task_of_seed()
    differ = sorted(s for s in ta.keys() & tb.keys() if _differing_keys(ta[s], tb[s]))
    if differ:
        return (f"{a.label} and {b.label} drew different tasks on {len(differ)} shared seeds (first {differ[0]}: "
                f"{ta[differ[0]]} vs {tb[differ[0]]})")
    return None


def compare_groups(groups: list[ReportGroup], against_first: bool = False) -> dict[tuple[str, str], RateComparison]:
    """Every pair (a, b) in the order given, b against a (or each later group against the first).

    Refused: repeated labels, different task variants or configurations, a seed that drew different tasks in the
    two groups (the stratified test's premise), and two groups that share episodes."""
    if len(groups) < 2:
        raise ValueError("need at least two groups to compare")
    labels = [g.label for g in groups]
    if len(set(labels)) != len(labels) or not all(labels):
        raise ValueError(f"group labels repeat or are empty: {labels} (give --names)")
    variants = {g.variant for g in groups}
    if len(variants) != 1:
        raise ValueError("groups of different task variants: " + ", ".join(f"{g.label} {g.variant}" for g in groups))
    pairs = [(groups[0], g) for g in groups[1:]] if against_first else list(combinations(groups, 2))
    out = {}
    for a, b in pairs:
        if why := _same_samples(a, b) or _task_mismatch(a, b):
            raise ValueError(why)
        sa, sb = a.by_seed(), b.by_seed()
        strata = [(*sa[s], *sb[s]) for s in sorted(sa.keys() & sb.keys())]
        out[(a.label, b.label)] = compare_rates(a.label, a.successes, len(a.outcomes), b.label, b.successes,
                                                len(b.outcomes), strata)
    return out


def _p(p: float | None) -> str:
    return "no shared seed" if p is None else f"{p:.2e}" if p < 1e-3 else f"{p:.3g}"


def report(groups: list[ReportGroup], against_first: bool = False) -> tuple[str, dict]:
    """The comparison as markdown (two tables) and as data (rounded as report.json is)."""
    cmps = compare_groups(groups, against_first)
    counts = {g.label: {e: g.count(e) for e in ("broke", "struck")} for g in groups}
    rows = [[g.label, f"`{g.path}:{g.name}`", wilson(g.successes, len(g.outcomes)).text(),
             "n/a" if counts[g.label]["broke"] is None else counts[g.label]["broke"],
             "n/a" if counts[g.label]["struck"] is None else counts[g.label]["struck"]] for g in groups]
    md = (f"Task: {groups[0].variant}.\n\n"
          + markdown_table(["group", "from", "success (Wilson 95 %)", "broke", "struck"], rows) + "\n"
          + markdown_table(["a", "b", "b - a [points]", "p (Fisher)", "marks", "p (stratified by seed)",
                            "intervals overlap"],
                           [[a, b, f"{100 * c.diff:+.1f}", _p(c.p_fisher), significance_marks(c.p_fisher),
                             _p(c.p_stratified) + ("" if c.p_stratified is None else f" ({c.n_strata} seeds)"),
                             "yes" if c.intervals_overlap else "no"] for (a, b), c in cmps.items()])
          + "\np (stratified by seed): the exact test stratified by evaluation seed (exact Cochran-Mantel-Haenszel) "
            "over the seeds both groups ran.\n")
    if unshared := unshared_task_keys(groups):
        md += (f"\nTask settings that only some of the reports record (written by another version; not compared): "
               f"{', '.join(unshared)}.\n")
    data = {"task": groups[0].variant,
            "groups": [{"label": g.label, "report": str(g.path), "group": g.name, "successes": g.successes,
                        "episodes": len(g.outcomes), **counts[g.label]} for g in groups],
            "comparisons": {f"{a} vs {b}": c.to_dict() for (a, b), c in cmps.items()},
            "task_keys_not_compared": unshared_task_keys(groups)}
    return md, rounded_floats(data)


__all__ = ["ReportGroup", "compare_groups", "load_group", "parse_spec", "report"]
