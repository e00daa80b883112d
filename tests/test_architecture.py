"""The allowed import directions, checked over the import graph of every module (imports inside functions too).

    teleproto   the wire protocol and the transport every node shares: imports nothing of ours
    teleserver  the server side (robot, simulation, drivers, control, recording, viewer, security, commands)
    clients     operator-side programs: may use teleserver's libraries, never its server (teleserver.server)
    policy      learning and the policy worker: may use teleserver's libraries and clients, never the server
    scenarios   the whole system under faults: drives the server with clients, so nothing imports it

and within them: drivers never import the server, the viewer or the commands; no module imports itself back
through others (no import cycle).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("teleproto", "teleserver", "clients", "policy", "scenarios")

# (importer prefix, forbidden import prefixes, why)
RULES = [
    ("teleproto", ("teleserver", "clients", "policy", "scenarios"), "the protocol imports nothing of ours"),
    ("teleserver", ("clients", "policy", "scenarios"), "the server side does not import its clients or the policy"),
    ("teleserver.drivers", ("teleserver.server", "teleserver.viewer", "teleserver.commands"),
     "drivers do not import the server"),
    ("clients", ("teleserver.server", "teleserver.commands", "policy", "scenarios"),
     "clients do not import the server or the policy"),
    ("policy", ("teleserver.server", "teleserver.commands", "scenarios"), "the policy does not import the server"),
]


def modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for top in PACKAGES:
        for path in (root / top).rglob("*.py"):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the modules of ours it imports (the module itself, or its package for `from p import name`)."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = defaultdict(set)
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")
                    base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" for a in node.names]
            for t in targets:
                r = resolve(t)
                if r is not None and r != mod:
                    graph[mod].add(r)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for start in list(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def violations(graph: dict[str, set[str]]) -> list[str]:
    def under(mod: str, prefix: str) -> bool:
        return mod == prefix or mod.startswith(prefix + ".")

    found = []
    for mod, targets in sorted(graph.items()):
        for importer, forbidden, why in RULES:
            if under(mod, importer):
                found += [f"{mod} imports {t}: {why}" for t in sorted(targets)
                          if any(under(t, f) for f in forbidden)]
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph(modules())


def test_the_import_directions_hold(graph):
    assert not violations(graph), "\n".join(violations(graph))


def test_there_is_no_import_cycle(graph):
    assert not cycles(graph), cycles(graph)


def test_the_check_fails_on_a_forbidden_import_and_on_a_cycle(tmp_path):
    """The checker itself: a small tree with one forbidden import and one cycle (imports inside functions too)."""
    files = {
        "teleproto/__init__.py": "",
        "teleproto/keys.py": "def f():\n    import teleserver\n",
        "teleserver/__init__.py": "",
        "teleserver/server/__init__.py": "",
        "teleserver/server/app.py": "from teleproto import keys\nfrom . import loop\n",
        "teleserver/server/loop.py": "from teleserver.server.app import x\n",
        "teleserver/drivers/__init__.py": "",
        "teleserver/drivers/sim.py": "import teleserver.server.app\n",
        "clients/__init__.py": "",
        "clients/c.py": "from policy import worker\n",
        "policy/__init__.py": "",
        "policy/worker.py": "from teleserver.drivers import sim\n",
        "scenarios/__init__.py": "",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    g = import_graph(modules(tmp_path))
    found = violations(g)
    assert "teleproto.keys imports teleserver: the protocol imports nothing of ours" in found
    assert "teleserver.drivers.sim imports teleserver.server.app: drivers do not import the server" in found
    assert "clients.c imports policy.worker: clients do not import the server or the policy" in found
    assert len(found) == 3, found  # policy -> teleserver.drivers is allowed
    assert cycles(g) == [["teleserver.server.app", "teleserver.server.loop"]]
