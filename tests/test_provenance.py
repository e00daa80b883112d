"""teleserver.provenance: the commit and dirty flag read from a real git checkout, and none outside one."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

import teleserver.provenance as prov
from teleserver.analysis.report import write_report
from teleserver.provenance import describe, git_commit, provenance

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _git(repo: Path, *args: str) -> str:
    cfg = ["-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false", "-c", "core.hooksPath=/dev/null"]
    return subprocess.run(["git", *cfg, "-C", str(repo), *args], check=True, capture_output=True,
                          text=True).stdout.strip()


@needs_git
def test_commit_and_dirty_of_a_checkout(tmp_path: Path):
    repo = tmp_path / "repo"
    (repo / "pkg").mkdir(parents=True)
    _git(repo, "init", "-q")
    (repo / "pkg" / "a.py").write_text("x = 1\n")
    (repo / ".gitignore").write_text("venv/\n")
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "one")
    head = _git(repo, "rev-parse", "HEAD")
    assert git_commit(repo / "pkg") == (head, False)
    assert git_commit(repo / "pkg", tracked="a.py") == (head, False)
    (repo / "pkg" / "notes.txt").write_text("untracked, not code\n")
    assert git_commit(repo / "pkg") == (head, False)
    (repo / "pkg" / "new.py").write_text("y = 2\n")  # untracked code that may have run: in no commit
    assert git_commit(repo / "pkg") == (head, True)
    (repo / "pkg" / "new.py").unlink()
    (repo / "pkg" / "a.py").write_text("x = 2\n")
    assert git_commit(repo / "pkg") == (head, True)
    # A copy in the checkout's ignored folder (an installed package) is no checkout of that code.
    (repo / "venv" / "pkg").mkdir(parents=True)
    (repo / "venv" / "pkg" / "a.py").write_text("x = 1\n")
    assert git_commit(repo / "venv" / "pkg", tracked="a.py") == (None, None)
    outside = tmp_path / "plain"
    outside.mkdir()
    assert git_commit(outside) == (None, None)
    assert git_commit(tmp_path / "missing") == (None, None)


def test_no_git_no_commit(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no git on it
    assert git_commit(Path(__file__).parent) == (None, None)


def test_this_process_and_a_report_name_the_code(tmp_path: Path):
    prov._read.cache_clear()  # read now, with git_commit below (the checkout may have moved since the first read)
    p = provenance()
    commit, dirty = git_commit()
    assert p.get("git_commit") == commit and all(isinstance(v, str) for v in p.values())
    if commit is not None:
        assert p["git_dirty"] == {True: "true", False: "false", None: "unknown"}[dirty]
        assert describe(p).startswith(f"commit {commit[:12]}")
    else:
        assert describe(p).startswith("commit unknown (no git checkout)")
    assert "mujoco" in p and "python" in p
    p["git_commit"] = "edited"
    assert provenance() != p  # each call a fresh copy: a product editing its copy changes no other's
    md, js = write_report(tmp_path / "r", "Title", [("S", "body")], {"x": 1.0}, ["cmd"])
    assert json.loads(js.read_text())["provenance"] == provenance()
    assert f"Code: {describe(provenance())}." in md.read_text()


def test_describe_marks_uncommitted_or_unknown_changes():
    base = {"teleserver": "0.1.0", "git_commit": "a" * 40}
    assert describe(base | {"git_dirty": "true", "python": "3.11.7"}) == (
        "commit aaaaaaaaaaaa with uncommitted changes; teleserver 0.1.0, python 3.11.7")
    assert describe(base | {"git_dirty": "false"}) == "commit aaaaaaaaaaaa; teleserver 0.1.0"
    assert describe(base | {"git_dirty": "unknown"}) == (
        "commit aaaaaaaaaaaa (uncommitted changes unknown); teleserver 0.1.0")
    assert describe({"teleserver": "0.1.0"}) == "commit unknown (no git checkout); teleserver 0.1.0"


def test_a_copy_without_a_checkout_names_the_commit_it_was_built_from(tmp_path: Path, monkeypatch):
    """The container image has no .git: its build argument, TELESERVER_GIT_COMMIT, is the commit."""
    monkeypatch.setenv("PATH", str(tmp_path))  # no git: as in the image, git_commit() finds nothing
    monkeypatch.setenv(prov.COMMIT_ENV, "b" * 40)
    prov._read.cache_clear()
    try:
        p = provenance()
        assert p["git_commit"] == "b" * 40 and p["git_dirty"] == "unknown"
        monkeypatch.setenv(prov.COMMIT_ENV, "")
        prov._read.cache_clear()
        assert "git_commit" not in provenance() and "git_dirty" not in provenance()
    finally:
        monkeypatch.undo()
        prov._read.cache_clear()  # the rest of the session reads the real checkout again
