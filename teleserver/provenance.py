"""What produced a result: the code's git commit (and whether it had changes not in it) and the versions of the
libraries that decide its numbers. Recordings, checkpoints, demonstration summaries, studies and reports carry it,
so a figure can be traced to the code that made it and regenerated with that code.

The commit is read with `git` from the checkout this package is imported from, once per process: the command-line
entry points read it at their start, so a checkout edited or committed to while a long run goes on does not
relabel it. A worktree gives its own commit; a copy git does not track (installed, or in an ignored folder), or a
machine without git, gives the commit in the environment variable TELESERVER_GIT_COMMIT (the container image's
build argument: docker/Dockerfile), else none.
"""

from __future__ import annotations

import functools
import importlib.metadata as md
import os
import platform
import subprocess
from pathlib import Path

# The libraries whose versions change a result's numbers (simulation, IK, learning, wire format).
PACKAGES = ("numpy", "mujoco", "placo", "eclipse-zenoh", "mcap", "torch", "torchvision")
GIT_TIMEOUT_S = 5.0
COMMIT_ENV = "TELESERVER_GIT_COMMIT"  # the commit of a copy without a checkout (an image's build argument)
# The caller's variables that would point git at another repository or index (a hook sets them).
_GIT_LOCATION = ("GIT_DIR", "GIT_WORK_TREE", "GIT_INDEX_FILE", "GIT_OBJECT_DIRECTORY", "GIT_COMMON_DIR",
                 "GIT_ALTERNATE_OBJECT_DIRECTORIES", "GIT_NAMESPACE", "GIT_PREFIX")


def _git(where: Path, *args: str) -> subprocess.CompletedProcess:
    # Without the optional index lock, so a status never makes a user's concurrent `git commit` fail.
    env = {k: v for k, v in os.environ.items() if k not in _GIT_LOCATION}
    return subprocess.run(["git", "--no-optional-locks", "-C", str(where), *args], capture_output=True, env=env,
                          timeout=GIT_TIMEOUT_S)


def git_commit(root: str | Path | None = None, tracked: str | None = None) -> tuple[str | None, bool | None]:
    """(commit sha, dirty) of the git checkout holding the folder `root`, where the file `tracked` in it is tracked
    (default: this package's folder and this module: an installed copy inside some checkout's ignored folder is no
    checkout of it). dirty: a tracked file differs from the commit, or an untracked, unignored .py file exists
    (code that may have run but is in no commit); None when git cannot tell. (None, None): not in a checkout (or
    not tracked by it), git missing or hanging."""
    where = Path(root) if root is not None else Path(__file__).resolve().parent
    tracked = tracked if tracked is not None or root is not None else Path(__file__).name
    try:
        sha = _git(where, "rev-parse", "HEAD")
        if sha.returncode != 0:
            return None, None
        if tracked is not None and _git(where, "ls-files", "--error-unmatch", tracked).returncode != 0:
            return None, None
        status = _git(where, "status", "--porcelain", "--untracked-files=all")
    except (OSError, subprocess.TimeoutExpired):
        return None, None
    if status.returncode != 0:
        return sha.stdout.decode().strip(), None
    lines = status.stdout.splitlines()
    dirty = any(not ln.startswith(b"??") or ln.rstrip(b'"').endswith(b".py") for ln in lines)
    return sha.stdout.decode().strip(), dirty


@functools.lru_cache(maxsize=1)
def _read() -> tuple[tuple[str, str], ...]:
    from teleserver import __version__

    out = {"teleserver": __version__}
    sha, dirty = git_commit()
    if sha is None and os.environ.get(COMMIT_ENV, "").strip():
        sha, dirty = os.environ[COMMIT_ENV].strip(), None  # what the image was built from; its changes unknown
    if sha is not None:
        out["git_commit"] = sha
        out["git_dirty"] = "unknown" if dirty is None else "true" if dirty else "false"
    out["python"] = platform.python_version()
    for pkg in PACKAGES:
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return tuple(out.items())


def provenance() -> dict[str, str]:
    """This process's code and library versions, as strings (an MCAP metadata record takes str -> str):
    teleserver, git_commit and git_dirty ("true", "false" or "unknown"; both absent without a checkout or
    TELESERVER_GIT_COMMIT), python,
    and each of PACKAGES installed. Read once per process (the first call); a fresh dict each call."""
    return dict(_read())


def describe(p: dict[str, str]) -> str:
    """One line for a report: the commit (short, and whether it had changes not in it) and the versions."""
    sha = p.get("git_commit")
    flag = {"true": " with uncommitted changes", "unknown": " (uncommitted changes unknown)"}
    code = "commit unknown (no git checkout)" if sha is None else f"commit {sha[:12]}{flag.get(p.get('git_dirty'), '')}"
    libs = ", ".join(f"{k} {v}" for k, v in p.items() if k not in ("git_commit", "git_dirty"))
    return f"{code}; {libs}"


__all__ = ["PACKAGES", "describe", "git_commit", "provenance"]
