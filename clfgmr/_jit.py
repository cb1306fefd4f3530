"""CasADi Functions compiled to machine code by the system C compiler, computing the same doubles.

:func:`compiled` generates a Function's C source (CasADi's code generator), compiles it with
:data:`FLAGS` into a private temporary folder and loads it back (``casadi.external``). The flags
forbid fused multiply-adds and fast-math, and the generated code performs the virtual machine's
operations in its order on the same libm, so the compiled Function returns the virtual
machine's results bit for bit (the tests check it: rollouts, the fit's residual Jacobian). Each
source is compiled once per process: the library is cached by the SHA-256 of the source, the
compiler and the flags, so two stages or two fits of the same structure share it.

The libraries are also kept between processes, in a private cache folder (:func:`cache_folder`:
``$CLFGMR_JIT_CACHE``, else ``$XDG_CACHE_HOME/clfgmr/jit`` or ``~/.cache/clfgmr/jit``), so the
next process that needs the same source (the same model simulated again, a fit of the same
structure, the folds of a sweep) loads it instead of compiling. A library is named by the
SHA-256 of its source, the compiler (path and ``--version``), the flags, the CasADi version and
the machine; it is written under a temporary name and renamed into place (a reader never sees
half a file); one the loader refuses is deleted and compiled again. The folder must belong to
the user and be writable by no one else (the libraries are loaded as code), else it is not used
(said once). It keeps at most :data:`CACHE_MAX_BYTES`, dropping the least recently used
libraries; ``$CLFGMR_JIT_CACHE=0`` keeps libraries for the process only. Deleting the folder is
always safe.

``$CLFGMR_JIT=0`` turns compilation off (every call returns the Function itself); so does the
absence of a working C compiler (``$CC``, ``cc``, ``gcc``, ``clang``) — the virtual machine then
computes the same numbers, only slower.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import casadi as ca

__all__ = ["FLAGS", "JIT_ENV", "CACHE_ENV", "CACHE_MAX_BYTES", "cache_folder", "compiled", "compiler", "enabled", "lookup"]

logger = logging.getLogger("clfgmr.jit")

#: Environment variable: ``0`` turns compilation off.
JIT_ENV = "CLFGMR_JIT"
#: Compiler flags: no fused multiply-adds, no fast-math (the virtual machine's doubles). ``-O1``:
#: these are long straight-line functions, which ``-O2`` compiles 1.5x slower for no faster code
#: (measured here: a vessel model's RK4 step, 16 000 instructions, 3.3 s vs 5.1 s to compile,
#: 1.24 vs 1.28 s for 51 200 steps; the 3-D fit's per-sample Jacobian 2.1 vs 2.3 s, 0.026 vs 0.033 s
#: per evaluation; the same doubles at -O1, -O2 and -O3).
FLAGS = ("-O1", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared")

#: Environment variable: the folder of the libraries kept between processes; ``0`` keeps none.
CACHE_ENV = "CLFGMR_JIT_CACHE"
#: The cache folder keeps at most this many bytes of libraries (least recently used go first).
CACHE_MAX_BYTES = 512 * 2**20
#: A partial copy older than this (seconds) was left by a process that died while writing it.
STALE_PARTIAL_S = 3600.0

_LOCK = threading.Lock()
_LIBRARIES: dict[str, ca.Function] = {}  # source hash -> loaded Function
_FAILED: set[str] = set()  # source hashes the compiler refused (not retried)
_FOLDER: list[Path] = []
_REFUSED: set[str] = set()  # cache folders already reported as unusable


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
    text = "\0".join([source, cc, _compiler_version(cc), *FLAGS, ca.CasadiMeta.version(), platform.machine()])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@functools.lru_cache(maxsize=8)
def _compiler_version(cc: str) -> str:
    """The first line of ``cc --version`` (part of a library's name: an upgraded compiler compiles anew)."""
    try:
        proc = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (proc.stdout.strip().splitlines() or ["unknown"])[0]


def cache_folder() -> Path | None:
    """The folder of the libraries kept between processes (see the module), created if need be;
    None when ``$CLFGMR_JIT_CACHE`` is ``0`` or the folder cannot be used (said once: it cannot be
    created, or it is not the user's own and private)."""
    value = os.environ.get(CACHE_ENV, "").strip()
    if value == "0":
        return None
    if value:
        folder = Path(value).expanduser()
    else:
        base = os.environ.get("XDG_CACHE_HOME", "").strip()
        folder = (Path(base) if base else Path.home() / ".cache") / "clfgmr" / "jit"
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        info = folder.stat()
    except OSError as err:
        why = f"it cannot be created ({err})"
    else:
        if hasattr(os, "getuid") and info.st_uid != os.getuid():
            why = "it belongs to another user"
        elif info.st_mode & 0o022:
            why = "others may write to it (the libraries in it are loaded as code)"
        else:
            return folder
    if str(folder) not in _REFUSED:
        _REFUSED.add(str(folder))
        logger.warning("not keeping compiled functions in %s: %s; set $%s to another folder (0: none)", folder, why,
                       CACHE_ENV)
    return None


def _from_cache(key: str, name: str) -> ca.Function | None:
    """The library ``key`` from the cache folder, or None (not there; one the loader refuses is deleted)."""
    folder = cache_folder()
    if folder is None:
        return None
    library = folder / f"{key}.so"
    if not library.is_file():
        return None
    try:
        out = ca.external(name, str(library))
    except RuntimeError as err:
        logger.warning("%s: the cached %s could not be loaded (%s); compiling it again", name, library,
                       str(err).strip()[:300])
        library.unlink(missing_ok=True)
        return None
    with contextlib.suppress(OSError):
        os.utime(library)  # recently used: kept by the pruning
    return out


def _prune(folder: Path) -> None:
    """Drop the least recently used libraries while the folder holds more than :data:`CACHE_MAX_BYTES`
    (down to three quarters of it; another process may be doing the same: missing files are fine),
    and the partial copies a process left when it died more than :data:`STALE_PARTIAL_S` ago."""
    now = time.time()
    for path in folder.glob(".*.partial"):
        with contextlib.suppress(OSError):
            if now - path.stat().st_mtime > STALE_PARTIAL_S:
                path.unlink()
    entries = []
    for path in folder.glob("*.so"):
        with contextlib.suppress(OSError):
            info = path.stat()
            entries.append((info.st_mtime, info.st_size, path))
    total = sum(size for _, size, _ in entries)
    if total <= CACHE_MAX_BYTES:
        return
    for _, size, path in sorted(entries):
        if total <= 0.75 * CACHE_MAX_BYTES:
            break
        with contextlib.suppress(OSError):
            path.unlink()
        total -= size


def _folder() -> Path:
    """A private temporary folder for the sources and libraries, removed when the process ends."""
    if not _FOLDER:
        folder = Path(tempfile.mkdtemp(prefix="clfgmr-jit-"))
        atexit.register(shutil.rmtree, folder, True)
        _FOLDER.append(folder)
    return _FOLDER[0]


def lookup(fn: ca.Function) -> ca.Function | None:
    """The compiled form of ``fn`` if the same source is compiled already (by this process, or in
    the cache folder), else None (never compiles: for callers to whom compiling would not pay)."""
    cc = _usable_compiler()
    if cc is None:
        return None
    key = _key(_source(fn), cc)
    with _LOCK:
        return _known(key, fn.name())


def _known(key: str, name: str) -> ca.Function | None:
    """The library ``key`` loaded by this process, or loaded now from the cache folder, or None
    (call with :data:`_LOCK` held)."""
    if key not in _LIBRARIES:
        cached = _from_cache(key, name)
        if cached is None:
            return None
        _LIBRARIES[key] = cached
    return _LIBRARIES[key]


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to machine code (the same results; see the module), or ``fn`` itself when
    compilation is off, there is no compiler, or the compiler fails (logged once per source)."""
    cc = _usable_compiler()
    if cc is None:
        return fn
    source = _source(fn)
    key = _key(source, cc)
    with _LOCK:
        if key in _FAILED:
            return fn
        known = _known(key, fn.name())
        if known is not None:
            return known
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
        _keep(library, key)
        return out


def _keep(library: Path, key: str) -> None:
    """Copy a library that loaded into the cache folder (under a temporary name, then renamed: a
    reader sees the whole file or none), and prune the folder."""
    folder = cache_folder()
    if folder is None:
        return
    partial = folder / f".{key}.{os.getpid()}.{threading.get_ident()}.partial"
    try:
        shutil.copyfile(library, partial)
        os.replace(partial, folder / f"{key}.so")
    except OSError as err:
        partial.unlink(missing_ok=True)
        logger.info("could not keep %s in %s: %s", library.name, folder, err)
        return
    _prune(folder)


def _failed(key: str, fn: ca.Function, why: str) -> ca.Function:
    """Remember that ``key`` cannot be compiled, say so once, and hand back ``fn``."""
    _FAILED.add(key)
    logger.warning("%s: %s; CasADi's virtual machine evaluates it (the same numbers, slower)", fn.name(), why)
    return fn
