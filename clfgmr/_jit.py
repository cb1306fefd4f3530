"""CasADi Functions compiled to machine code by the system C compiler, computing the same doubles.

:func:`compiled` generates a Function's C source (CasADi's code generator), compiles it with
:data:`FLAGS` into a private temporary folder and loads it back (``casadi.external``). The flags
forbid fused multiply-adds and fast-math, and the generated code performs the virtual machine's
operations in its order on the same libm, so the compiled Function returns the virtual
machine's results bit for bit (the tests check it: rollouts, the fit's residual Jacobian). Each
source is compiled once per process: the library is cached by the SHA-256 of the source, the
compiler and the flags, so two stages or two fits of the same structure share it.

``$CLFGMR_JIT=0`` turns compilation off (every call returns the Function itself); so does the
absence of a working C compiler (``$CC``, ``cc``, ``gcc``, ``clang``) — the virtual machine then
computes the same numbers, only slower.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import casadi as ca

__all__ = ["FLAGS", "JIT_ENV", "compiled", "compiler", "enabled", "lookup"]

logger = logging.getLogger("clfgmr.jit")

#: Environment variable: ``0`` turns compilation off.
JIT_ENV = "CLFGMR_JIT"
#: Compiler flags: no fused multiply-adds, no fast-math (the virtual machine's doubles). ``-O1``:
#: these are long straight-line functions, which ``-O2`` compiles 1.5x slower for no faster code
#: (measured here: a vessel model's RK4 step, 16 000 instructions, 3.3 s vs 5.1 s to compile,
#: 1.24 vs 1.28 s for 51 200 steps; the 3-D fit's per-sample Jacobian 2.1 vs 2.3 s, 0.026 vs 0.033 s
#: per evaluation; the same doubles at -O1, -O2 and -O3).
FLAGS = ("-O1", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared")

_LOCK = threading.Lock()
_LIBRARIES: dict[str, ca.Function] = {}  # source hash -> loaded Function
_FAILED: set[str] = set()  # source hashes the compiler refused (not retried)
_FOLDER: list[Path] = []


def enabled() -> bool:
    """Whether compilation is allowed (``$CLFGMR_JIT`` is not ``0``) and a compiler exists."""
    return _usable_compiler() is not None


def _usable_compiler() -> str | None:
    """The compiler to use, or None when compilation is off or there is none."""
    return None if os.environ.get(JIT_ENV, "1").strip() == "0" else compiler()


def compiler() -> str | None:
    """Path of the C compiler: ``$CC``, ``cc``, ``gcc`` or ``clang``, the first found (None: none)."""
    for candidate in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if candidate:
            found = shutil.which(candidate)
            if found:
                return found
    return None


def _source(fn: ca.Function) -> str:
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    return str(gen.dump())


def _key(source: str, cc: str) -> str:
    text = "\0".join([source, cc, *FLAGS])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _folder() -> Path:
    """A private temporary folder for the sources and libraries, removed when the process ends."""
    if not _FOLDER:
        folder = Path(tempfile.mkdtemp(prefix="clfgmr-jit-"))
        atexit.register(shutil.rmtree, folder, True)
        _FOLDER.append(folder)
    return _FOLDER[0]


def lookup(fn: ca.Function) -> ca.Function | None:
    """The compiled form of ``fn`` if this process has compiled the same source already, else None
    (never compiles: for callers to whom compiling would not pay)."""
    cc = _usable_compiler()
    if cc is None:
        return None
    with _LOCK:
        return _LIBRARIES.get(_key(_source(fn), cc))


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to machine code (the same results; see the module), or ``fn`` itself when
    compilation is off, there is no compiler, or the compiler fails (logged once per source)."""
    cc = _usable_compiler()
    if cc is None:
        return fn
    source = _source(fn)
    key = _key(source, cc)
    with _LOCK:
        if key in _LIBRARIES:
            return _LIBRARIES[key]
        if key in _FAILED:
            return fn
        folder = _folder()
        c_file, library = folder / f"{key}.c", folder / f"{key}.so"
        c_file.write_text(source)
        proc = subprocess.run([cc, *FLAGS, str(c_file), "-o", str(library), "-lm"], capture_output=True, text=True,
                              check=False)
        if proc.returncode != 0:
            return _failed(key, fn, f"compiling failed ({cc}): {proc.stderr.strip()[:500]}")
        try:
            out = ca.external(fn.name(), str(library))
        except RuntimeError as err:  # a library the loader refuses: the compiler's fault, not the fit's
            return _failed(key, fn, f"loading {library.name} failed ({cc}): {str(err).strip()[:500]}")
        _LIBRARIES[key] = out
        return out


def _failed(key: str, fn: ca.Function, why: str) -> ca.Function:
    """Remember that ``key`` cannot be compiled, say so once, and hand back ``fn``."""
    _FAILED.add(key)
    logger.warning("%s: %s; CasADi's virtual machine evaluates it (the same numbers, slower)", fn.name(), why)
    return fn
