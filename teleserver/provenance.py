"""What produced a result: the code's git commit (and whether it had uncommitted changes) and the versions of the
libraries that decide its numbers. Recordings, checkpoints, demonstration summaries, studies and reports carry it,
so a figure can be traced to the code that made it and regenerated with that code.

The commit is read with `git` from the checkout this package is imported from (a worktree gives its own commit);
an installed copy without a checkout, or a machine without git, gives None.
"""

from __future__ import annotations

import functools
import importlib.metadata as md
import platform
import subprocess
from pathlib import Path

# The libraries whose versions change a result's numbers (simulation, IK, learning, wire format).
PACKAGES = ("numpy", "mujoco", "placo", "eclipse-zenoh", "mcap", "torch", "torchvision")
GIT_TIMEOUT_S = 5.0


def git_commit(root: str | Path | None = None) -> tuple[str | None, bool | None]:
    """(commit sha, dirty) of the git checkout holding `root` (default: this package's); dirty: tracked files differ
    from the commit. (None, None) when `root` is not in a checkout or git is missing or hangs."""
    where = Path(root) if root is not None else Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=GIT_TIMEOUT_S)
        if sha.returncode != 0:
            return None, None
        status = subprocess.run(["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=GIT_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired):
        return None, None
    dirty = bool(status.stdout.strip()) if status.returncode == 0 else None
    return sha.stdout.strip(), dirty


@functools.lru_cache(maxsize=1)
def provenance() -> dict[str, str]:
    """This process's code and library versions, as strings (an MCAP metadata record takes str -> str):
    teleserver, git_commit and git_dirty ("true"/"false"; absent without a checkout), python, and each of PACKAGES
    installed. Computed once per process."""
    from teleserver import __version__

    out = {"teleserver": __version__}
    sha, dirty = git_commit()
    if sha is not None:
        out["git_commit"] = sha
        if dirty is not None:
            out["git_dirty"] = "true" if dirty else "false"
    out["python"] = platform.python_version()
    for pkg in PACKAGES:
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def describe(p: dict[str, str]) -> str:
    """One line for a report: the commit (short, and whether it had uncommitted changes) and the versions."""
    sha = p.get("git_commit")
    code = "no git checkout" if sha is None else (
        f"commit {sha[:12]}" + (" with uncommitted changes" if p.get("git_dirty") == "true" else ""))
    libs = ", ".join(f"{k} {v}" for k, v in p.items() if k not in ("git_commit", "git_dirty"))
    return f"{code}; {libs}"


__all__ = ["PACKAGES", "describe", "git_commit", "provenance"]
