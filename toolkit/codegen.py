"""C code generation for CasADi Functions, compiled once and cached on disk: the one policy the
compiled closed loop, the NMPC and the tuning share.

* **compiler**: ``$QUADLOAD_CC``, else ``$CC``, else ``gcc``; a multi-word command is split like a
  shell does (``QUADLOAD_CC="ccache gcc"``) and a leading ``~`` is expanded.
* **flags**: :data:`CFLAGS`. No ``-ffast-math``: NaN tests and IEEE semantics are part of the
  loops. ``-ffp-contract=off`` and, on x86-64, ``-mno-fma`` etc. (:data:`NO_FUSED_FLAGS`: GCC 12's SLP
  vectorizer formed ``vfmaddsub`` despite the first): no fused multiply-adds, so compiled code
  computes what CasADi's virtual machine computes, to the bit (tests/test_compiled.py);
  ``-march=native`` still vectorises for this CPU (a 30 s Case 1 closed loop: 35.7 ms against
  36.5 ms without it, 33.8 ms with fusion allowed, here).
  ``-fno-semantic-interposition``: CasADi's runtime helpers (``casadi_fmax``, ``casadi_sq``, ...) are
  external functions, which ``-fPIC`` alone may not inline (a library loaded later could replace
  them); nothing replaces them here, so calls to them inline (in a file cut into units, below, too).
  With :data:`MINMAX_PRELUDE` (below)
  a 20 s multibody rollout's compiled loop ran in 0.87-0.92 of its time (``pid+cbf``, ``proposed``,
  ``pid``, the same numbers to the bit: ``python examples/compiled_flags.py``).
* **fmax and fmin inline**: the helpers call C's ``fmax``/``fmin`` (a filtered law's CBF QP ~700
  times a control period), a call into libm each. :data:`MINMAX_PRELUDE`, included before the
  generated file, defines them as the two comparisons libm's x86-64 versions compute (ties and
  a NaN against a number as libm has them), used only where :func:`inline_minmax` finds this
  process's libm agreeing on every case of :data:`MINMAX_CASES` to the bit: compiled code computes
  what it computed calling libm (CasADi's virtual machine differs from both only where it always
  did: the sign of a tie of zeros, a NaN's payload).
* **cache directory**: ``$QUADLOAD_CACHE`` (``~`` expanded), else ``<repo>/.cache/quadload``.
* **key**: SHA-256 of :data:`CODEGEN_VERSION`, CasADi's version, the compiler's command and
  version line, the flags, the CPU's model and feature flags (what ``-march=native`` compiles
  for: a cache shared between machines keeps one artifact per CPU type), the serialised
  Functions and which of them also get their ``Function.jacobian()`` (``jacobians=``) or their
  one-direction reverse mode ``Function.reverse(1)`` (``reverses=``: both are
  built only on a cache miss; CasADi's version, in the key, fixes what they are). Same problem,
  same key: a second run, or a second process, does not recompile.
* **units**: a generated file above :data:`SPLIT_BYTES` (the design graph) is cut into translation
  units (:func:`split_units`) compiled side by side, at most :func:`compile_jobs` compilers at once
  (``$QUADLOAD_COMPILE_JOBS``, else the usable cores), then linked: the same results to the bit.
* **writing**: the library is compiled to a temporary file beside its final name and renamed
  into place: a crash or Ctrl-C (the compilers are killed first) never leaves a half-written
  library. One process compiles an artifact at a time (:func:`artifact_lock`, a ``flock`` on a
  file the holder removes): a second process asking for it (another Dask worker, the demo's
  background compiles) waits and loads the first one's library instead of compiling it again.
* **fallback**: no compiler, or a failed compile: one warning line on stderr (once per process and
  message), then the Functions run uncompiled on CasADi's virtual machine (same answers, slower).
* **progress**: a compile (not a cache hit) writes one line on stderr, ``quadload: compiling <stem>
  (<compiler>) ...`` when it starts and its duration when it ends (a first NMPC build compiles for
  a few seconds); a process that finds another compiling the same artifact writes ``quadload:
  waiting for another process compiling <stem> ...`` and how long it waited; only where stderr is
  a terminal, or ``$QUADLOAD_PROGRESS`` = 1 (0: never).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import hashlib
import importlib
import math
import os
import platform
import re
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca

from toolkit.errors import QuadloadError, warn_once
from toolkit.progress import PROGRESS_ENV
from toolkit.progress import bar as progress_bar
from toolkit.progress import mode as progress_mode

REPO_ROOT = Path(__file__).resolve().parents[1]
# flock, for artifact_lock (POSIX only: on Windows the lock does nothing)
fcntl = None if sys.platform == "win32" else importlib.import_module("fcntl")
CACHE_ENV, COMPILER_ENV = "QUADLOAD_CACHE", "QUADLOAD_CC"
DEFAULT_CACHE = REPO_ROOT / ".cache" / "quadload"
# x86-64: no fused multiply-add instructions at all. -ffp-contract=off alone stops GCC fusing a * b + c, but
# GCC 12's SLP vectorizer still formed vfmaddsub / vfmsubadd (one rounding for a multiply and an alternating
# add / subtract) out of the generated code, and where it did depended on inlining: compiled loops were 3e-14 to
# 2e-13 off CasADi's virtual machine over 11 s, and a file cut into units off the whole file's (measured; the
# same class as https://github.com/erincatto/box2d/issues/1086). The scalar code never used FMA, so nothing is
# slower (0.99 of the loop's time). AVX-512 brings its own fused instructions, which -mno-fma leaves on (gcc -S
# of substep_free for -march=skylake-avx512 -mno-fma: two vfmaddsub; with -mno-avx512f none). Other machines'
# FMA is part of their base ISA: there the tests that hold compiled code to the VM say whether it fuses.
NO_FUSED_FLAGS = ("-mno-fma", "-mno-fma4", "-mno-avx512f") if platform.machine() in ("x86_64", "AMD64") else ()
CFLAGS = ("-O3", "-march=native", *NO_FUSED_FLAGS, "-ffp-contract=off", "-fno-math-errno", "-fno-semantic-interposition",
          "-fPIC", "-shared")
CODEGEN_VERSION = "4"  # bump when the way artifacts are built changes (the key then changes with it)
# a generated file above SPLIT_BYTES is compiled as translation units of about UNIT_BYTES of Functions
# each, side by side (:func:`split_units`): the design graph's 2.7 MB compiled in 41 s of one core,
# as units 25 s on two (docs/compiled.md); smaller files (the loops, 0.3 MB, 3-5 s) stay whole.
# Not in the key (the units give the whole file's results to the bit): bump CODEGEN_VERSION with them
SPLIT_BYTES, UNIT_BYTES = 1_000_000, 256_000
COMPILE_JOBS_ENV = "QUADLOAD_COMPILE_JOBS"

# included before every generated file where libm agrees (inline_minmax); in the key when used
MINMAX_PRELUDE = """#include <math.h>
/* quadload: C's fmax/fmin as this libm computes them (toolkit.codegen.inline_minmax checked it):
   ties (+0, -0 too) give the second argument, a NaN against a number gives the number */
static inline double quadload_fmax(double a, double b) { return a > b ? a : (b != b ? a : b); }
static inline double quadload_fmin(double a, double b) { return a < b ? a : (b != b ? a : b); }
#define fmax quadload_fmax
#define fmin quadload_fmin
"""
_NAN2 = struct.unpack("<d", struct.pack("<Q", 0x7FF8_0000_0000_0001))[0]  # a quiet NaN with another payload
# (a, b) pairs the prelude must agree with libm on, to the bit: signed zeros, infinities, NaNs, subnormals
MINMAX_CASES = tuple((a, b) for a in (0.0, -0.0, 1.0, -1.0, 2.5, math.inf, -math.inf, math.nan, _NAN2, 5e-324, -1e308)
                     for b in (0.0, -0.0, 1.0, -1.0, 2.5, math.inf, -math.inf, math.nan, -math.nan, 5e-324, 1e308))


def _bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def prelude_fmax(a: float, b: float) -> float:
    """What :data:`MINMAX_PRELUDE`'s ``fmax`` computes, in Python."""
    return a if a > b else (a if b != b else b)


def prelude_fmin(a: float, b: float) -> float:
    """What :data:`MINMAX_PRELUDE`'s ``fmin`` computes, in Python."""
    return a if a < b else (a if b != b else b)


@lru_cache(maxsize=1)
def inline_minmax() -> bool:
    """Whether this process's libm computes ``fmax``/``fmin`` as :data:`MINMAX_PRELUDE` does on every
    case of :data:`MINMAX_CASES`, to the bit (False: no libm found, or one case differs; then the
    generated code calls libm as before)."""
    name = ctypes.util.find_library("m")
    if name is None:
        return False
    try:
        libm = ctypes.CDLL(name)
    except OSError:
        return False
    for fn, mine in (("fmax", prelude_fmax), ("fmin", prelude_fmin)):
        f = getattr(libm, fn)
        f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double, ctypes.c_double]
        if any(_bits(f(a, b)) != _bits(mine(a, b)) for a, b in MINMAX_CASES):
            return False
    return True


def show_progress() -> bool:
    """Whether compiles announce themselves: ``$QUADLOAD_PROGRESS`` (1 or 0), else when stderr is
    a terminal (a log or a test's captured stderr stays as it was)."""
    env = os.environ.get(PROGRESS_ENV)
    if env in ("0", "1"):
        return env == "1"
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


def compile_jobs() -> int:
    """How many compiler processes one compile runs at once: ``$QUADLOAD_COMPILE_JOBS``, else the
    cores this process may use."""
    env = os.environ.get(COMPILE_JOBS_ENV, "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise QuadloadError(f"${COMPILE_JOBS_ENV} must be a whole number, not '{env}'") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity on this platform
        return max(1, os.cpu_count() or 1)


def cache_dir() -> Path:
    """Where compiled artifacts live: ``$QUADLOAD_CACHE``, else ``<repo>/.cache/quadload``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else DEFAULT_CACHE


def compiler_command(compiler: str | None = None) -> list[str]:
    """The compiler as an argument list: ``compiler``, else ``$QUADLOAD_CC``, ``$CC``, ``gcc``."""
    text = compiler or os.environ.get(COMPILER_ENV) or os.environ.get("CC") or "gcc"
    cmd = shlex.split(text)
    if cmd:
        cmd[0] = os.path.expanduser(cmd[0])
    return cmd


@lru_cache(maxsize=8)
def _compiler_version(cmd: tuple[str, ...]) -> str | None:
    """The first line of ``cmd --version``, or None when the compiler cannot be run."""
    if not cmd or shutil.which(cmd[0]) is None:
        return None
    try:
        out = subprocess.run([*cmd, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return (out.stdout.strip().splitlines() or ["unknown"])[0]


@lru_cache(maxsize=1)
def numerics_class() -> str:
    """The x86-64 micro-architecture level of this CPU (``x86_64-v4``: AVX-512; ``-v3``: AVX2 and
    FMA; ``-v2``), else the machine name. Floating-point results in the last bits depend on it:
    OpenBLAS, NumPy and HPIPM's BLASFEO pick their kernels at run time, and -march=native compiles
    for it; records of exact numbers (``tests/data/setpoint_golden-<class>.npz``) are per class."""
    flags: set[str] = set()
    for line in cpu_fingerprint().splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
    if platform.machine() != "x86_64" or not flags:
        return platform.machine()
    if {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"} <= flags:
        return "x86_64-v4"
    if {"avx2", "fma", "bmi2", "movbe"} <= flags:
        return "x86_64-v3"
    return "x86_64-v2"


@lru_cache(maxsize=1)
def cpu_fingerprint() -> str:
    """The CPU's model name and feature flags (what -march=native compiles for)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return f"{platform.machine()} {platform.processor()}"
    keep = [ln for ln in lines if ln.startswith(("model name", "flags", "Features", "CPU part"))]
    return "\n".join(dict.fromkeys(keep))  # the first processor's lines, once


@dataclass(frozen=True)
class Artifact:
    """How a set of Functions was obtained: a shared library in the cache, or (``path`` None)
    CasADi's virtual machine and the reason."""

    path: Path | None  # the shared library; None: not compiled
    key: str  # the cache key (see the module docstring)
    prefix: str  # the C file's stem: CasADi prefixes its helper symbols with it
    compile_s: float  # compiler time spent by this process (0.0 when the library came from the cache)
    seconds: float  # wall time of the whole request (hashing, generating, compiling, loading)
    cached: bool  # the library was already in the cache
    reason: str = ""  # why not compiled, when not

    @property
    def compiled(self) -> bool:
        return self.path is not None

    @property
    def library(self) -> Path | None:
        return self.path


def compile_functions(functions: Sequence[ca.Function], stem: str, directory: Path | None = None,
                      compiler: str | None = None, jacobians: Sequence[int] = (), reverses: Sequence[int] = (),
                      extra_c: str = "", cflags: Sequence[str] | None = None, minmax_prelude: bool | None = None) -> Artifact:
    """C for ``functions`` (exported by name) compiled into one shared library, cached by key;
    ``jacobians``: indices of functions whose ``jacobian()`` (named ``jac_<name>``) is exported too;
    ``reverses``: indices of functions whose ``reverse(1)`` (a vector-Jacobian product, named
    ``adj1_<name>``) is exported too; ``extra_c``: C source appended to the generated file (it may
    call the exported Functions; part of the key). ``cflags`` (default :data:`CFLAGS`) and
    ``minmax_prelude`` (default :func:`inline_minmax`) are for comparing builds
    (``examples/compiled_flags.py``); both are in the key.

    On a compiler problem the returned artifact has ``path`` None and the ``reason``; the warning
    line says so once."""
    t0 = time.perf_counter()
    cmd = compiler_command(compiler)
    version = _compiler_version(tuple(cmd))
    h = hashlib.sha256()
    cflags = tuple(CFLAGS if cflags is None else cflags)
    prelude = MINMAX_PRELUDE if (inline_minmax() if minmax_prelude is None else minmax_prelude) else ""
    for part in (CODEGEN_VERSION, ca.__version__, " ".join(cmd), version or "none", " ".join(cflags), cpu_fingerprint(), prelude):
        h.update(part.encode())
        h.update(b"\0")
    for fn in functions:
        h.update(fn.serialize().encode())
    if jacobians:
        h.update(f"jacobians {sorted(jacobians)}".encode())
    if reverses:
        h.update(f"reverses {sorted(reverses)}".encode())
    if extra_c:
        h.update(b"extra_c\0" + extra_c.encode())
    key = h.hexdigest()[:24]
    prefix = f"{stem}_{key}"

    def fallback(reason: str, message: str) -> Artifact:
        warn_once(message)
        return Artifact(None, key, prefix, 0.0, time.perf_counter() - t0, False, reason)

    if version is None:
        reason = f"compiler '{' '.join(cmd)}' not found"
        return fallback(reason, f"no C compiler found ({reason}; set $QUADLOAD_CC or $CC): generated code runs "
                                "uncompiled on CasADi's virtual machine (same answers, slower)")
    directory = cache_dir() if directory is None else Path(directory).expanduser()
    so = directory / f"{prefix}.so"
    if so.is_file():
        return Artifact(so, key, prefix, 0.0, time.perf_counter() - t0, True)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        reason = f"cache directory {directory} is not writable ({exc.strerror or exc})"
        return fallback(reason, f"{reason}: {stem} runs uncompiled on CasADi's virtual machine (slower)")
    # one compiler per artifact across processes: a second one (a Dask worker, the demo's prefetch) waits,
    # then loads what the first wrote; the wait says so (a compile can take a minute)
    progress, waiting = show_progress(), []

    def announce_wait() -> None:
        waiting.append(time.perf_counter())
        if progress:
            print(f"quadload: waiting for another process compiling {stem} ...", end="", file=sys.stderr, flush=True)

    with artifact_lock(directory / f".{prefix}.lock", on_wait=announce_wait):
        if waiting and progress:
            print(f" {time.perf_counter() - waiting[0]:.1f} s", file=sys.stderr, flush=True)
        if so.is_file():
            return Artifact(so, key, prefix, 0.0, time.perf_counter() - t0, True)
        t_cc = time.perf_counter()
        if progress:
            print(f"quadload: compiling {stem} ({' '.join(cmd)}) ...", end="", file=sys.stderr, flush=True)
        with tempfile.TemporaryDirectory(dir=directory, prefix=f".{stem}-") as tmp:
            c_file = f"{prefix}.c"
            cg = ca.CodeGenerator(c_file, {"with_header": False})
            for fn in _with_derivatives(functions, jacobians, reverses):
                cg.add(fn)
            cg.generate(tmp + os.sep)
            source = (Path(tmp) / c_file).read_text()
            flags = list(cflags)
            if prelude:  # before the generated file (and before each of its units)
                (Path(tmp) / "quadload_prelude.h").write_text(prelude)
                flags = ["-include", str(Path(tmp) / "quadload_prelude.h"), *flags]
            units = split_units(source, UNIT_BYTES, extra_c) if len(source) > SPLIT_BYTES else None
            partial = Path(tmp) / "out.so"
            if units is None:  # one unit: the file as generated, extra_c at its end
                if extra_c:
                    with open(Path(tmp) / c_file, "a") as f:
                        f.write("\n" + extra_c)
                steps = [[[*cmd, *flags, str(Path(tmp) / c_file), "-o", str(partial), "-lm"]]]
            else:  # the units side by side (gcc runs one core each), then one link
                objects = []
                for u, text in enumerate(units):
                    (Path(tmp) / f"{prefix}_u{u}.c").write_text(text)
                    objects.append(str(Path(tmp) / f"{prefix}_u{u}.o"))
                # the units inline differently from the whole file (what a unit exports to the others is inlinable
                # in its own unit): the same numbers only because no flag lets GCC fuse (NO_FUSED_FLAGS;
                # tests/test_codegen_units.py holds split and whole files equal)
                compile_only = [f for f in flags if f != "-shared"]
                largest_first = sorted(range(len(units)), key=lambda u: -len(units[u]))  # the longest compiles start first
                steps = [[[*cmd, *compile_only, "-c", str(Path(tmp) / f"{prefix}_u{u}.c"), "-o", objects[u]] for u in largest_first],
                         [[*cmd, *cflags, *objects, "-o", str(partial), "-lm"]]]  # linking: no prelude
            res, reason = None, ""
            deadline = time.perf_counter() + 900
            try:
                for argvs in steps:
                    results = _run_all_with_progress(argvs, f"compiling {stem} (once; cached in {directory})",
                                                     timeout=deadline - time.perf_counter(), jobs=compile_jobs())
                    res = next((r for r in results if r.returncode != 0), results[0])
                    if res.returncode != 0:
                        break
            except (OSError, subprocess.SubprocessError) as exc:
                res, reason = None, f"'{' '.join(cmd)}' failed ({exc})"
            if res is not None and res.returncode != 0:
                reason = f"'{' '.join(cmd)}' failed: {(res.stderr.strip().splitlines() or ['no message'])[0]}"
            if res is None or res.returncode != 0:
                if progress:
                    print(" failed", file=sys.stderr, flush=True)
                return fallback(reason, f"compiling {stem}: {reason}; it runs uncompiled on CasADi's virtual machine (slower)")
            os.chmod(partial, 0o755)  # readable by other users of a shared cache
            os.replace(partial, so)  # whole or not at all
        compile_s = time.perf_counter() - t_cc
        if progress:
            print(f" {compile_s:.1f} s", file=sys.stderr, flush=True)
        return Artifact(so, key, prefix, compile_s, time.perf_counter() - t0, False)


@contextlib.contextmanager
def artifact_lock(path: Path, timeout_s: float = 960.0, on_wait: Callable[[], None] | None = None):
    """An exclusive lock held by one process (and one thread) at a time: ``flock`` on ``path``, which
    the holder removes when it lets go (no file stays behind). A waiter that locked a file its holder
    had already removed locks the new one instead (the inode test below), so two processes never hold
    it together. Past ``timeout_s`` of waiting (a compile's own limit is 900 s) it goes on without the
    lock: two compilers then write the same bytes, each renamed into place whole. Ctrl-C stops the wait.
    ``on_wait`` is called once, when the lock is found held (a wait begins), and not at all otherwise."""
    if fcntl is None:  # no flock on this platform: compile side by side, as before
        yield
        return
    deadline = time.monotonic() + timeout_s
    fd, waited = None, False
    while fd is None:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:  # a cache directory this process cannot write: no lock (the compile reports it)
            yield
            return
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if not waited and on_wait is not None:
                        on_wait()
                    waited = True
                    if time.monotonic() > deadline:
                        os.close(fd)
                        yield
                        return
                    time.sleep(0.05)
            try:
                live = os.stat(path)
            except FileNotFoundError:
                live = None
            mine = os.fstat(fd)
            if live is None or (live.st_ino, live.st_dev) != (mine.st_ino, mine.st_dev):
                os.close(fd)  # the previous holder removed the file we locked: lock the current one
                fd = None
        except BaseException:
            if fd is not None:
                os.close(fd)
            raise
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)


def _run_with_progress(argv: list[str], label: str, timeout: float) -> subprocess.CompletedProcess:
    """``subprocess.run(argv)`` (output captured) with a progress bar of the elapsed time: a
    compile can take a minute and must not look like a hang. A bar on a terminal only: in a log
    the compile's own line (:func:`show_progress`) says it, with its time."""
    return _run_all_with_progress([argv], label, timeout, jobs=1)[0]


def _run_all_with_progress(argvs: list[list[str]], label: str, timeout: float, jobs: int) -> list[subprocess.CompletedProcess]:
    """Each of ``argvs`` run (output captured), at most ``jobs`` at a time, in order of start; one
    progress bar of the elapsed time over them (as :func:`_run_with_progress`). Results in the order
    of ``argvs``. On any exception (Ctrl-C, ``timeout`` [s] over all) the running ones are killed
    and waited for before it propagates."""
    todo = list(enumerate(argvs))
    running: list[tuple[int, subprocess.Popen]] = []
    results: dict[int, subprocess.CompletedProcess] = {}
    t0 = time.perf_counter()
    with progress_bar(label, None, unit="s", leave=False, enabled=progress_mode() == "bar") as bar:
        try:
            while todo or running:
                while todo and len(running) < max(1, jobs):
                    i, argv = todo.pop(0)
                    # its own process group: an interrupt kills the driver's cc1 and as too, which hold its
                    # pipes (killing gcc alone left cc1 compiling for up to a minute while we waited on them)
                    running.append((i, subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                                        start_new_session=True)))
                i, proc = running[0]
                try:  # the oldest one; the others' pipes are small enough (a compiler's messages) to wait
                    out, err = proc.communicate(timeout=0.5 if len(running) == 1 else 0.1)
                    running.pop(0)
                    results[i] = subprocess.CompletedProcess(argvs[i], proc.returncode, out, err)
                except subprocess.TimeoutExpired:
                    for k, (j, other) in enumerate(running[1:], 1):
                        if other.poll() is not None:  # finished first: collect it, start the next
                            out, err = other.communicate()
                            results[j] = subprocess.CompletedProcess(argvs[j], other.returncode, out, err)
                            running.pop(k)
                            break
                    if time.perf_counter() - t0 > timeout:
                        raise
                    bar.update(round(time.perf_counter() - t0) - bar.n)
        finally:
            for _, proc in running:  # interrupted or timed out: no compiler (nor its children) outlives the request
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
    return [results[i] for i in range(len(argvs))]


def compile_cached(functions: Sequence[ca.Function], stem: str, compiler: str | None = None,
                   directory: Path | None = None, jacobians: Sequence[int] = (),
                   reverses: Sequence[int] = ()) -> tuple[list[ca.Function], Artifact]:
    """The Functions as compiled externals (same names, inputs and outputs) and their artifact,
    followed by the Jacobians of ``functions[i]`` for i in ``jacobians`` (sorted), then their
    ``reverse(1)`` for i in ``reverses`` (sorted); uncompiled
    (expanded to SX where they allow it) when the artifact has no library."""
    art = compile_functions(functions, stem, directory=directory, compiler=compiler, jacobians=jacobians, reverses=reverses)
    if not art.compiled:
        return [_uncompiled(f) for f in _with_derivatives(functions, jacobians, reverses)], art
    names = ([f.name() for f in functions] + [f"jac_{functions[i].name()}" for i in sorted(jacobians)]
             + [f"adj1_{functions[i].name()}" for i in sorted(reverses)])
    return [ca.external(name, str(art.path)) for name in names], art


def _with_derivatives(functions: Sequence[ca.Function], jacobians: Sequence[int], reverses: Sequence[int]) -> list[ca.Function]:
    """``functions``, then the Jacobians of those in ``jacobians``, then the reverse(1) of those in ``reverses``."""
    return (list(functions) + [functions[i].jacobian() for i in sorted(jacobians)]
            + [functions[i].reverse(1) for i in sorted(reverses)])


def _uncompiled(f: ca.Function) -> ca.Function:
    try:
        return f.expand()
    except RuntimeError:  # a Function that cannot be expanded (e.g. calls a solver) stays MX
        return f


def symbol_name(text: str) -> str:
    """``text`` as a valid CasADi Function / C symbol name: letters, digits and single
    underscores, starting with a letter ('proposed+cbf' -> 'proposed_cbf')."""
    name = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", text)).strip("_")
    return name if name[:1].isalpha() else f"f_{name}"


# -- one generated file as several translation units ---------------------------------------------------

_EXPORT = "CASADI_SYMBOL_EXPORT"
_GENERATED = re.compile(r"casadi_f\d+")  # CasADi's names of the Functions a file calls internally
_HEAD = re.compile(r"^(static\s+)?((?:CASADI_SYMBOL_EXPORT\s+)?)(?:const\s+)?[A-Za-z_]\w*[\s*]+(\w+)\s*\(", re.S)
_LEXEMES = re.compile(r'/\*.*?\*/|//[^\n]*|"(?:\\.|[^"\\])*"|\'(?:\\.|[^\'\\])*\'', re.S)


@dataclass
class _Item:
    """One top-level piece of a generated C file: ``kind`` 'common' (preprocessor lines, comments,
    read-only data: every unit gets them) or 'function' (a generated Function, an exported entry
    point or a runtime helper such as ``casadi_copy``: exactly one unit defines it)."""

    kind: str
    text: str
    name: str = ""
    static: bool = False


def _top_level_items(source: str) -> list[_Item] | None:
    """``source`` (CasADi's generated C) as top-level items in order, or None where a piece is not
    one this splitter knows (then the file is compiled whole)."""
    items: list[_Item] = []
    lines = source.split("\n")
    i, cxx = 0, 0
    while i < len(lines):
        line = lines[i]
        s = line.strip()
        if cxx or not s or s.startswith("#"):  # preprocessor, blank, or inside an `#ifdef __cplusplus`
            if s.startswith("#ifdef __cplusplus") or (cxx and s.startswith("#if")):
                cxx += 1
            elif cxx and s.startswith("#endif"):
                cxx -= 1
            items.append(_Item("common", line + "\n"))
            i += 1
            continue
        if s.startswith("/*"):  # a comment, possibly over several lines
            j = i
            while "*/" not in lines[j] and j + 1 < len(lines):
                j += 1
            if not lines[j].rstrip().endswith("*/"):
                return None
            items.append(_Item("common", "\n".join(lines[i:j + 1]) + "\n"))
            i = j + 1
            continue
        depth, opened, j = 0, False, i
        while j < len(lines):  # one declaration or definition: until its braces close
            code = _LEXEMES.sub(" ", lines[j])
            depth += code.count("{") - code.count("}")
            opened = opened or "{" in code
            j += 1
            tail = code.rstrip()
            if depth == 0 and (tail.endswith(";") or (opened and tail.endswith("}"))):
                break
        else:
            return None
        text = "\n".join(lines[i:j]) + "\n"
        i = j
        head = _LEXEMES.sub(" ", text.split("{", 1)[0] if "{" in text else text)
        if text.startswith("static const ") and "=" in head and "(" not in head.split("=")[0]:
            items.append(_Item("common", text))  # read-only data (sparsity patterns, constants)
            continue
        m = _HEAD.match(text)
        if m is None or not text.rstrip().endswith("}") or "=" in head:
            return None  # e.g. mutable file-scope state: one copy only, so the file stays whole
        static, exported, name = bool(m.group(1)), bool(m.group(2)), m.group(3)
        if not static and not exported and not _GENERATED.fullmatch(name):
            items.append(_Item("function", text, name))  # a runtime helper (casadi_copy, ...)
        elif static == bool(_GENERATED.fullmatch(name)) and static != exported:
            items.append(_Item("function", text, name, static))
        else:
            return None
    return items


def _prototype(item: _Item) -> str:
    """``item``'s declaration (without ``static``: a function another unit calls is external)."""
    head = item.text.split("{", 1)[0].strip()
    return (head[len("static"):].lstrip() if item.static else head) + ";\n"


def split_units(source: str, unit_bytes: int, extra_c: str = "") -> list[str] | None:
    """``source`` (CasADi's generated C) as translation units that, compiled separately and linked,
    make the library the whole file makes, to the bit: each function is defined in one unit
    (contiguous runs of the file's order of at most ``unit_bytes`` [bytes of C], or one function
    larger than that), every unit has the file's preprocessor lines and read-only data, and a
    declaration of each function it calls from another unit (which then loses its ``static``; its
    name carries the file's unique prefix). The runtime helpers stay defined once, external, as in
    the whole file: static copies in each unit let gcc inline ``casadi_fmax`` and co., which changed
    results in the last bits. ``extra_c`` goes at the end of the last unit, as it goes at the end
    of the whole file. None when that makes one unit, or the file has a piece this does not know."""
    items = _top_level_items(source)
    if items is None:
        return None
    functions = [k for k, it in enumerate(items) if it.kind == "function"]
    owner: dict[int, int] = {}
    unit, size = 0, 0
    for k in functions:
        n = len(items[k].text)
        if size and size + n > unit_bytes:
            unit, size = unit + 1, 0
        owner[k] = unit
        size += n
    units = unit + 1
    if units < 2:
        return None
    defined = {items[k].name: k for k in functions}
    word = re.compile(r"\b(" + "|".join(map(re.escape, defined)) + r")\s*\(")
    calls = {k: {defined[n] for n in word.findall(_LEXEMES.sub(" ", items[k].text)) if defined[n] != k} for k in functions}
    extra_calls = {defined[n] for n in word.findall(_LEXEMES.sub(" ", extra_c))} if extra_c else set()
    last = units - 1
    external = {c for k in functions for c in calls[k] if owner[c] != owner[k]} | {c for c in extra_calls if owner[c] != last}
    needs: list[set[int]] = [set() for _ in range(units)]
    for k in functions:
        needs[owner[k]] |= {c for c in calls[k] if owner[c] != owner[k]}
    needs[last] |= {c for c in extra_calls if owner[c] != last}
    out = []
    for u in range(units):
        parts, declared = [], False
        for k, it in enumerate(items):
            if it.kind == "function" and owner[k] != u:
                continue
            if it.kind == "function" and not declared:  # the other units' Functions this one calls, before its first own
                parts += [_prototype(items[c]) for c in sorted(needs[u])]
                declared = True
            text = it.text
            if it.kind == "function" and k in external:
                text = text[len("static"):].lstrip() if it.static else text
            parts.append(text)
        out.append("".join(parts) + (("\n" + extra_c) if extra_c and u == last else ""))
    return out
