"""teleserver.provenance: the commit and dirty flag read from a real git checkout, and none outside one."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from teleserver.analysis.report import write_report
from teleserver.provenance import describe, git_commit, provenance

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout.strip()


def test_commit_and_dirty_of_a_checkout(tmp_path: Path):
    repo = tmp_path / "repo"
    (repo / "pkg").mkdir(parents=True)
    _git(repo, "init", "-q")
    (repo / "pkg" / "a.py").write_text("x = 1\n")
    _git(repo, "add", ".")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    head = _git(repo, "rev-parse", "HEAD")
    assert git_commit(repo / "pkg") == (head, False)
    (repo / "pkg" / "new.py").write_text("y = 2\n")  # untracked: not a change to the committed code
    assert git_commit(repo / "pkg") == (head, False)
    (repo / "pkg" / "a.py").write_text("x = 2\n")
    assert git_commit(repo / "pkg") == (head, True)
    outside = tmp_path / "plain"
    outside.mkdir()
    assert git_commit(outside) == (None, None)
    assert git_commit(tmp_path / "missing") == (None, None)


def test_this_process_and_a_report_name_the_code(tmp_path: Path):
    p = provenance()
    here = Path(__file__).resolve().parent
    commit, dirty = git_commit(here)
    assert p.get("git_commit") == commit and all(isinstance(v, str) for v in p.values())
    if commit is not None:
        assert p["git_dirty"] == ("true" if dirty else "false")
        assert describe(p).startswith(f"commit {commit[:12]}")
    else:
        assert describe(p).startswith("no git checkout")
    assert "mujoco" in p and "python" in p
    md, js = write_report(tmp_path / "r", "Title", [("S", "body")], {"x": 1.0}, ["cmd"])
    assert json.loads(js.read_text())["provenance"] == p
    assert f"Code: {describe(p)}." in md.read_text()


def test_describe_marks_uncommitted_changes():
    line = describe({"teleserver": "0.1.0", "git_commit": "a" * 40, "git_dirty": "true", "python": "3.11.7"})
    assert line == "commit aaaaaaaaaaaa with uncommitted changes; teleserver 0.1.0, python 3.11.7"
    assert describe({"teleserver": "0.1.0"}) == "no git checkout; teleserver 0.1.0"
