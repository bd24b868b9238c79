"""C code generation for CasADi Functions, compiled once and cached on disk: the one policy the
compiled closed loop, the NMPC and the tuning share.

* **compiler**: ``$QUADLOAD_CC``, else ``$CC``, else ``gcc``; a multi-word command is split like a
  shell does (``QUADLOAD_CC="ccache gcc"``) and a leading ``~`` is expanded.
* **flags**: :data:`CFLAGS`. No ``-ffast-math``: NaN tests and IEEE semantics are part of the
  loops. ``-ffp-contract=off``: no fused multiply-adds, so compiled code computes what CasADi's
  virtual machine computes, to the bit; ``-march=native`` still vectorises for this CPU (a 30 s
  Case 1 closed loop: 35.7 ms against 36.5 ms without it, 33.8 ms with fusion allowed, here).
* **cache directory**: ``$QUADLOAD_CACHE`` (``~`` expanded), else ``<repo>/.cache/quadload``.
* **key**: SHA-256 of :data:`CODEGEN_VERSION`, CasADi's version, the compiler's command and
  version line, the flags, the CPU's model and feature flags (what ``-march=native`` compiles
  for: a cache shared between machines keeps one artifact per CPU type), the serialised
  Functions and which of them also get their ``Function.jacobian()`` (``jacobians=``) or their
  one-direction reverse mode ``Function.reverse(1)`` (``reverses=``: both are
  built only on a cache miss; CasADi's version, in the key, fixes what they are). Same problem,
  same key: a second run, or a second process, does not recompile.
* **writing**: the library is compiled to a temporary file beside its final name and renamed
  into place: a crash never leaves a half-written library; concurrent workers write the same bytes.
* **fallback**: no compiler, or a failed compile: one warning line on stderr (once per process and
  message), then the Functions run uncompiled on CasADi's virtual machine (same answers, slower).
* **progress**: a compile (not a cache hit) writes one line on stderr, ``quadload: compiling <stem>
  (<compiler>) ...`` when it starts and its duration when it ends (a first NMPC build compiles for
  a few seconds); only where stderr is a terminal, or ``$QUADLOAD_PROGRESS`` = 1 (0: never).
"""

from __future__ import annotations

import hashlib
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca

from toolkit.errors import warn_once
from toolkit.progress import PROGRESS_ENV
from toolkit.progress import bar as progress_bar
from toolkit.progress import mode as progress_mode

REPO_ROOT = Path(__file__).resolve().parents[1]
CACHE_ENV, COMPILER_ENV = "QUADLOAD_CACHE", "QUADLOAD_CC"
DEFAULT_CACHE = REPO_ROOT / ".cache" / "quadload"
CFLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared")
CODEGEN_VERSION = "2"  # bump when the way artifacts are built changes (the key then changes with it)

def show_progress() -> bool:
    """Whether compiles announce themselves: ``$QUADLOAD_PROGRESS`` (1 or 0), else when stderr is
    a terminal (a log or a test's captured stderr stays as it was)."""
    env = os.environ.get(PROGRESS_ENV)
    if env in ("0", "1"):
        return env == "1"
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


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
                      extra_c: str = "") -> Artifact:
    """C for ``functions`` (exported by name) compiled into one shared library, cached by key;
    ``jacobians``: indices of functions whose ``jacobian()`` (named ``jac_<name>``) is exported too;
    ``reverses``: indices of functions whose ``reverse(1)`` (a vector-Jacobian product, named
    ``adj1_<name>``) is exported too; ``extra_c``: C source appended to the generated file (it may
    call the exported Functions; part of the key).

    On a compiler problem the returned artifact has ``path`` None and the ``reason``; the warning
    line says so once."""
    t0 = time.perf_counter()
    cmd = compiler_command(compiler)
    version = _compiler_version(tuple(cmd))
    h = hashlib.sha256()
    for part in (CODEGEN_VERSION, ca.__version__, " ".join(cmd), version or "none", " ".join(CFLAGS), cpu_fingerprint()):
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
    t_cc = time.perf_counter()
    progress = show_progress()
    if progress:
        print(f"quadload: compiling {stem} ({' '.join(cmd)}) ...", end="", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory(dir=directory, prefix=f".{stem}-") as tmp:
        c_file = f"{prefix}.c"
        cg = ca.CodeGenerator(c_file, {"with_header": False})
        for fn in _with_derivatives(functions, jacobians, reverses):
            cg.add(fn)
        cg.generate(tmp + os.sep)
        if extra_c:
            with open(Path(tmp) / c_file, "a") as f:
                f.write("\n" + extra_c)
        partial = Path(tmp) / "out.so"
        try:
            res = _run_with_progress([*cmd, *CFLAGS, str(Path(tmp) / c_file), "-o", str(partial), "-lm"],
                                     f"compiling {stem} (once; cached in {directory})", timeout=900)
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


def _run_with_progress(argv: list[str], label: str, timeout: float) -> subprocess.CompletedProcess:
    """``subprocess.run(argv)`` (output captured) with a progress bar of the elapsed time: a
    compile can take a minute and must not look like a hang. A bar on a terminal only: in a log
    the compile's own line (:func:`show_progress`) says it, with its time."""
    with progress_bar(label, None, unit="s", leave=False, enabled=progress_mode() == "bar") as bar, \
            subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        t0 = time.perf_counter()
        while True:
            try:
                out, err = proc.communicate(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                if time.perf_counter() - t0 > timeout:
                    proc.kill()
                    raise
                bar.update(round(time.perf_counter() - t0) - bar.n)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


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
