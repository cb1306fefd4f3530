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

A long function compiles slowly at ``-O1`` (the register allocator: the warped fit's per-sample
Jacobian, 21 000 instructions, takes 5.4 s) and quickly without optimisation (0.8 s at
:data:`QUICK_FLAGS`, running ~1.6x slower). :func:`tiered` gives such a function compiled without
optimisation at once and starts the optimised compilation in the background (a compiler process;
nothing of CasADi runs off the main thread), for the caller to switch to when it is ready; every
tier computes the same doubles. Only the optimised library goes to the cache folder, also when it
finished unasked before the process exits (one still compiling then is stopped).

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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

__all__ = ["FLAGS", "QUICK_FLAGS", "TIERED_MIN_INSTRUCTIONS", "JIT_ENV", "CACHE_ENV", "CACHE_MAX_BYTES", "cache_folder",
           "compiled", "compiler", "enabled", "lookup", "tiered"]

logger = logging.getLogger("clfgmr.jit")

#: Environment variable: ``0`` turns compilation off.
JIT_ENV = "CLFGMR_JIT"
#: Compiler flags: no fused multiply-adds, no fast-math (the virtual machine's doubles). ``-O1``:
#: these are long straight-line functions, which ``-O2`` compiles 1.5x slower for no faster code
#: (measured here: a vessel model's RK4 step, 16 000 instructions, 3.3 s vs 5.1 s to compile,
#: 1.24 vs 1.28 s for 51 200 steps; the 3-D fit's per-sample Jacobian 2.1 vs 2.3 s, 0.026 vs 0.033 s
#: per evaluation; the same doubles at -O1, -O2 and -O3).
FLAGS = ("-O1", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared")
#: The quick tier of :func:`tiered`: no optimisation, the same doubles (the tests check it).
#: Measured here on the warped fit's per-sample Jacobian (LASA CShape, ``FitOptions.faithful()``,
#: 21 227 instructions): 0.77 s to compile against 5.4 s at :data:`FLAGS`, 57 against 38 ms a
#: stage iteration (docs/benchmarks.md, "Compiling in two tiers").
QUICK_FLAGS = ("-O0", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared")
#: :func:`tiered` compiles functions of at least this many instructions in two tiers (below it
#: the optimised compilation takes about a second or less: not worth a second library).
TIERED_MIN_INSTRUCTIONS = 8000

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
_PENDING: dict[str, _Pending] = {}  # source hash -> its optimised compilation, running in the background


@dataclass
class _Pending:
    """An optimised compilation started by :func:`tiered`: the compiler's process, its output files."""

    process: subprocess.Popen[bytes]
    library: Path
    errors: Path

    def done(self) -> bool:
        return self.process.poll() is not None


def _stop_pending() -> None:
    """At exit: stop the compilations still running (their folder is about to be removed), and
    keep in the cache folder those that finished but were never asked for (a stage that ended
    before its optimised library was ready): the next process of the same structure loads it
    instead of compiling it again (a library the loader refuses is deleted there, see
    :func:`_from_cache`)."""
    for key, pending in list(_PENDING.items()):
        if pending.process.poll() is None:
            with contextlib.suppress(OSError, subprocess.TimeoutExpired):
                pending.process.kill()
                pending.process.wait(timeout=5)
        elif pending.process.returncode == 0 and pending.library.is_file():
            _keep(pending.library, key)
    _PENDING.clear()


if hasattr(os, "register_at_fork"):  # a forked child cannot wait for its parent's compilers
    os.register_at_fork(after_in_child=_PENDING.clear)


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


def _key(source: str, cc: str, flags: tuple[str, ...] = FLAGS) -> str:
    text = "\0".join([source, cc, _compiler_version(cc), *flags, ca.CasadiMeta.version(), platform.machine()])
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
        atexit.register(_stop_pending)  # runs first (last in, first out): no compiler writes in the folder as it goes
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
    """``fn`` compiled to machine code (the same results; see the module), or, when compilation
    is off, there is no compiler, or the compiler fails (logged once per source), ``fn`` itself
    (its quick tier if :func:`tiered` compiled one). Waits for the optimised compilation
    :func:`tiered` started, if there is one."""
    cc = _usable_compiler()
    if cc is None:
        return fn
    source = _source(fn)
    key = _key(source, cc)
    with _LOCK:
        fallback = _LIBRARIES.get(_key(source, cc, QUICK_FLAGS), fn)  # the quick tier: the same doubles
        instead = "CasADi's virtual machine" if fallback is fn else "the unoptimised library"
        if key in _FAILED:
            return fallback
        known = _known(key, fn.name())
        if known is not None:
            return known
        pending = _PENDING.pop(key, None)
        if pending is None:
            library = _write(source, key)
            proc = subprocess.run([cc, *FLAGS, str(library.with_suffix(".c")), "-o", str(library), "-lm"],
                                  capture_output=True, text=True, check=False)
            returncode, stderr = proc.returncode, proc.stderr
        else:
            library, returncode = pending.library, pending.process.wait()
            stderr = pending.errors.read_text(errors="replace")
        if returncode != 0:
            return _failed(key, fallback, f"compiling failed ({cc}): {stderr.strip()[:500]}", instead)
        out = _load(key, fn, library, cc, instead)
        if out is fn:
            return fallback
        _LIBRARIES[key] = out
        _keep(library, key)
        return out


def tiered(fn: ca.Function, optimise: bool = True) -> tuple[ca.Function, Callable[[], bool] | None]:
    """``fn`` compiled for use now, and a test of whether its optimised form is ready.

    ``(compiled(fn), None)`` when that needs no compiling (this process or the cache folder has
    the library), when ``fn`` has fewer than :data:`TIERED_MIN_INSTRUCTIONS` instructions, or
    when compilation is off. Otherwise the optimised compilation starts in the background and
    ``fn`` is compiled at once with :data:`QUICK_FLAGS` (``fn`` itself if that fails); the test
    turns true when the background compiler has finished, after which :func:`compiled` returns
    the optimised library without waiting. ``optimise=False``: only the quick form (for a
    function used too briefly to pay for the optimised compilation), and no test; a function
    below :data:`TIERED_MIN_INSTRUCTIONS` is then compiled only if it is already (as
    :func:`lookup`). Every form computes the same doubles."""
    cc = _usable_compiler()
    if cc is None:
        return fn, None
    if fn.n_instructions() < TIERED_MIN_INSTRUCTIONS:
        return (compiled(fn) if optimise else lookup(fn) or fn), None
    source = _source(fn)
    key = _key(source, cc)
    with _LOCK:
        known = None if key in _FAILED else _known(key, fn.name())
        if known is not None:
            return known, None
        pending = _PENDING.get(key)
        if optimise and key not in _FAILED:
            if pending is None:
                library = _write(source, key)
                errors = library.with_suffix(".err")
                with errors.open("wb") as sink:
                    process = subprocess.Popen([cc, *FLAGS, str(library.with_suffix(".c")), "-o", str(library), "-lm"],
                                               stdout=subprocess.DEVNULL, stderr=sink)
                pending = _PENDING[key] = _Pending(process, library, errors)
    quick_key = _key(source, cc, QUICK_FLAGS)
    with _LOCK:
        quick = _LIBRARIES.get(quick_key)
        if quick is None and quick_key not in _FAILED:
            library = _write(source, quick_key)
            proc = subprocess.run([cc, *QUICK_FLAGS, str(library.with_suffix(".c")), "-o", str(library), "-lm"],
                                  capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                _FAILED.add(quick_key)
                logger.info("%s: the quick compilation failed (%s); the virtual machine evaluates it until the "
                            "optimised one is ready", fn.name(), proc.stderr.strip()[:300])
            else:
                loaded = _load(quick_key, fn, library, cc)  # refused: marked failed, said once
                if loaded is not fn:
                    quick = _LIBRARIES[quick_key] = loaded  # for this process only: the optimised one is kept
    return (fn if quick is None else quick), (pending.done if optimise and pending is not None else None)


def _write(source: str, key: str) -> Path:
    """Write ``source`` as ``<key>.c`` in the private folder; the path of its library ``<key>.so``."""
    folder = _folder()
    (folder / f"{key}.c").write_text(source)
    return folder / f"{key}.so"


def _load(key: str, fn: ca.Function, library: Path, cc: str, instead: str = "CasADi's virtual machine") -> ca.Function:
    """The library compiled from ``fn``'s source, loaded; ``fn`` (and ``key`` marked failed) when
    the loader refuses it (``instead``: what evaluates it then, for the message)."""
    try:
        return ca.external(fn.name(), str(library))
    except RuntimeError as err:  # a library the loader refuses: the compiler's fault, not the fit's
        return _failed(key, fn, f"loading {library.name} failed ({cc}): {str(err).strip()[:500]}", instead)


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


def _failed(key: str, fn: ca.Function, why: str, instead: str = "CasADi's virtual machine") -> ca.Function:
    """Remember that ``key`` cannot be compiled, say so once (``instead``: what evaluates it),
    and hand back ``fn``."""
    _FAILED.add(key)
    logger.warning("%s: %s; %s evaluates it (the same numbers, slower)", fn.name(), why, instead)
    return fn
