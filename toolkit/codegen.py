"""C code generation for CasADi Functions, compiled once and cached on disk.

``compile_cached(functions, stem)`` generates C for the Functions (one translation unit, CasADi's
``CodeGenerator``), hashes that source together with the compiler command and CasADi's version,
and loads ``<cache>/<stem>_<hash>.so`` with ``casadi.external``; only when that file is missing is
the compiler run (to a temporary file beside it, then renamed: a crash never leaves a half-written
library). Same problem, same hash: a second run, or a second process, does not recompile.

Cache directory: the environment variable ``QUADLOAD_CACHE`` if set, else ``.cache/quadload``
under the repository root (gitignored). Compiler: ``QUADLOAD_CC`` if set, else ``CC``, else ``gcc``.
If the compiler is missing or fails, the Functions are returned uncompiled (CasADi's virtual
machine, SX-expanded where possible) after one warning line on stderr per process.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CACHE = REPO_ROOT / ".cache" / "quadload"
FLAGS = ("-O2", "-fPIC", "-shared")
# bump when the way artifacts are built changes (the hash then changes with it)
CODEGEN_VERSION = "1"

_warned: set[str] = set()


def cache_dir() -> Path:
    """Where compiled artifacts live: $QUADLOAD_CACHE, else <repo>/.cache/quadload."""
    env = os.environ.get("QUADLOAD_CACHE")
    return Path(env).expanduser() if env else DEFAULT_CACHE


def default_compiler() -> str:
    return os.environ.get("QUADLOAD_CC") or os.environ.get("CC") or "gcc"


@dataclass(frozen=True)
class CompileInfo:
    """How a set of Functions was obtained."""

    compiled: bool  # True: a shared library is in use
    cached: bool  # True: the library was already in the cache (no compiler run)
    seconds: float  # wall time of code generation, compilation (if any) and loading [s]
    library: Path | None
    key: str  # hash of (generated source, compiler, flags, CasADi version)
    reason: str = ""  # why not compiled, when not


def _warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        print(f"quadload: warning: {message}", file=sys.stderr)


def source_of(functions: Sequence[ca.Function], stem: str) -> str:
    cg = ca.CodeGenerator(f"{stem}.c", {"with_header": False})
    for f in functions:
        cg.add(f)
    return cg.dump()


def compile_cached(functions: Sequence[ca.Function], stem: str, compiler: str | None = None,
                   directory: Path | None = None) -> tuple[list[ca.Function], CompileInfo]:
    """The Functions as compiled externals (same names, inputs and outputs), and how.

    Falls back to the Functions themselves (expanded to SX when they allow it) if no compiler
    can build them; the warning says so once per process.
    """
    t0 = time.perf_counter()
    compiler = compiler or default_compiler()
    src = source_of(functions, stem)
    key = hashlib.sha256("\n".join([CODEGEN_VERSION, ca.__version__, compiler, " ".join(FLAGS), src]).encode()).hexdigest()[:20]
    directory = Path(directory) if directory is not None else cache_dir()
    lib = directory / f"{stem}_{key}.so"
    cached = lib.is_file()
    if not cached:
        problem = _build(src, lib, compiler)
        if problem is not None:
            _warn_once(f"cannot compile the generated C of {stem} ({problem}); running it uncompiled (slower)")
            return [_uncompiled(f) for f in functions], CompileInfo(False, False, time.perf_counter() - t0, None, key, problem)
    out = [ca.external(f.name(), str(lib)) for f in functions]
    return out, CompileInfo(True, cached, time.perf_counter() - t0, lib, key)


def _uncompiled(f: ca.Function) -> ca.Function:
    try:
        return f.expand()
    except RuntimeError:  # a Function that cannot be expanded (e.g. calls a solver) stays MX
        return f


def _build(src: str, lib: Path, compiler: str) -> str | None:
    """Compile ``src`` into ``lib``; None on success, else a one-line reason."""
    cmd = shlex.split(compiler)
    if not cmd or shutil.which(cmd[0]) is None:
        return f"compiler '{compiler}' not found"
    try:
        lib.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cache directory {lib.parent} not writable: {exc}"
    with tempfile.TemporaryDirectory(prefix="quadload_cg_") as tmp:
        c_file = Path(tmp) / f"{lib.stem}.c"
        c_file.write_text(src)
        fd, partial = tempfile.mkstemp(dir=lib.parent, prefix=f".{lib.stem}.", suffix=".so")
        os.close(fd)
        try:
            run = subprocess.run([*cmd, *FLAGS, str(c_file), "-o", partial, "-lm"], capture_output=True, text=True)
            if run.returncode != 0:
                first = (run.stderr.strip().splitlines() or ["no message"])[0]
                return f"'{compiler}' failed: {first}"
            os.chmod(partial, 0o755)  # mkstemp's 0600 would hide a shared cache from other users
            os.replace(partial, lib)
        finally:
            Path(partial).unlink(missing_ok=True)
    return None
