"""No fused multiply-add instruction in compiled code (toolkit.codegen.NO_FUSED_FLAGS).

-ffp-contract=off stops GCC fusing a * b + c, but GCC 12's SLP vectorizer still joins a multiply with an
alternating subtract / add into one vfmaddsub / vfmsubadd (one rounding instead of two): compiled loops
were then 3e-14 off CasADi's virtual machine. A four-line probe of that pattern, compiled to assembly with
the toolkit's flags for this CPU and for AVX2 and AVX-512 targets, has no fused instruction; without
NO_FUSED_FLAGS it has one (so the test can fail)."""

from __future__ import annotations

import platform
import re
import subprocess

import pytest

from toolkit import codegen

PROBE = """
void addsub(double *restrict o, const double *restrict a, const double *restrict b, const double *restrict c) {
  o[0] = a[0] * b[0] - c[0];
  o[1] = a[1] * b[1] + c[1];
  o[2] = a[2] * b[2] - c[2];
  o[3] = a[3] * b[3] + c[3];
}
"""
FUSED = re.compile(r"\bv?fn?m(add|sub)\w*")


def _assembly(flags: list[str], source) -> subprocess.CompletedProcess:
    return subprocess.run([*codegen.compiler_command(), *flags, "-S", "-o", "-", str(source)],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="x86-64 flags and instructions")
@pytest.mark.parametrize("march", ["native", "haswell", "znver3", "skylake-avx512"])
def test_the_compile_flags_leave_no_fused_multiply_add(tmp_path, march):
    source = tmp_path / "addsub.c"
    source.write_text(PROBE)
    flags = [f"-march={march}" if f == "-march=native" else f for f in codegen.CFLAGS if f != "-shared"]
    res = _assembly(flags, source)
    if res.returncode != 0:
        pytest.skip(f"the compiler does not build for -march={march}: {res.stderr.strip()[:200]}")
    assert not FUSED.search(res.stdout), FUSED.search(res.stdout).group(0)
    bare = _assembly([f for f in flags if f not in codegen.NO_FUSED_FLAGS], source)
    if not FUSED.search(bare.stdout):
        pytest.skip(f"this compiler does not fuse the probe for -march={march} even without the flags")
