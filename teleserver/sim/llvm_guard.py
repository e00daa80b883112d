"""Keeps `import triton` from crashing a process that has rendered with Mesa's software OpenGL.

Mesa's llvmpipe (EGL's swrast driver, libOSMesa) links the system's libLLVM and is loaded with RTLD_GLOBAL, so
after the first render that LLVM's symbols are in the process's global scope. triton's libtriton.so carries its own
LLVM (another version) whose symbols are not bound locally: loaded after Mesa, its relocations bind to Mesa's
libLLVM and its static initialisers crash (SIGSEGV in llvm::DebugCounter / cl::Option registration). torch imports
triton whenever torch._dynamo is imported (torchvision.ops, torch.compile, ...), so "render, then import
torchvision.ops" killed the process (exit 139). The other order is safe: libtriton, loaded first and RTLD_LOCAL,
keeps its own symbols, and Mesa's LLVM never sees them.

`install()` (done by `import teleserver`) puts a finder first on sys.meta_path that, when triton is about to be
imported and an LLVM is already in the global scope, reports triton as not installed (ModuleNotFoundError, which
torch treats as "no triton": CPU code, and torch.compile's CPU backend, need none). It costs nothing otherwise: a
name comparison per import, one dlsym when triton is imported. On a GPU's EGL (no Mesa) triton loads as usual.
To use triton in a process that renders with Mesa, import it (or torch._dynamo) before the first render.
"""

from __future__ import annotations

import ctypes
import logging
import sys

log = logging.getLogger(__name__)

# C++ symbols every LLVM since 2016 exports (the command-line option and debug-counter registries that libtriton's
# static initialisers call): found in the global scope means another LLVM would capture triton's references.
LLVM_PROBES = ("_ZN4llvm2cl6Option11addArgumentEv", "_ZN4llvm12DebugCounter8instanceEv")


def foreign_llvm_loaded() -> bool:
    """True when an LLVM library's symbols are in the process's global scope (dlsym on the main program's handle
    searches it: the executable, its dependencies and every library loaded with RTLD_GLOBAL)."""
    try:
        scope = ctypes.CDLL(None)
    except OSError:  # no dynamic loader to ask (not Linux / glibc): nothing to protect against
        return False
    return any(hasattr(scope, name) for name in LLVM_PROBES)


class TritonGuard:
    """A sys.meta_path finder: triton is "not installed" once a foreign LLVM is global (see the module doc)."""

    def __init__(self) -> None:
        self.refused = 0

    def find_spec(self, name: str, path=None, target=None):
        if name != "triton" or not foreign_llvm_loaded():
            return
        if not self.refused:
            log.warning("not importing triton: this process rendered with Mesa's software OpenGL, whose LLVM would "
                        "capture triton's and crash it; torch continues without triton (the CPU needs none). Import "
                        "torch._dynamo (or triton) before the first render to have both.")
        self.refused += 1
        raise ModuleNotFoundError("triton is not loaded in a process that rendered with Mesa's LLVM (it would "
                                  "crash there; see teleserver.sim.llvm_guard)", name="triton")

    def invalidate_caches(self) -> None:
        pass


def install() -> TritonGuard:
    """Put the guard first on sys.meta_path (idempotent); returns it."""
    for finder in sys.meta_path:
        if isinstance(finder, TritonGuard):
            return finder
    guard = TritonGuard()
    sys.meta_path.insert(0, guard)
    return guard


__all__ = ["LLVM_PROBES", "TritonGuard", "foreign_llvm_loaded", "install"]
