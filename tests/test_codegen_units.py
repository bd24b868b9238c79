"""A large generated file compiled as translation units side by side (toolkit.codegen.split_units):
the same results to the bit as the whole file, the same fallback when a compile fails, nothing
left in the cache when interrupted."""

import ctypes
import os
import re
import signal
import sys
import textwrap
import threading
import time

import casadi as ca
import numpy as np
import pytest

from toolkit import codegen, errors
from toolkit.compiled import rollout
from toolkit.simulation.scenario import load_scenario


def _fake_compiler(tmp_path, body: str) -> str:
    """An executable answering ``--version`` like a compiler and running ``body`` (Python, with
    ``argv``) otherwise."""
    script = tmp_path / "fake-cc"
    script.write_text(f"#!{sys.executable}\nimport os, sys, time\nargv = sys.argv[1:]\n"
                      "if argv == ['--version']:\n    print('fake-cc 1.0'); sys.exit(0)\n" + textwrap.dedent(body))
    script.chmod(0o755)
    return str(script)


def _nested() -> ca.Function:
    """A Function calling Functions (CasADi emits each as its own C function) with the runtime
    helpers the real graphs use (fmin, fmax, sq, sincos, atan2)."""
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    inner = ca.Function("inner", [x, p], [ca.vertcat(ca.sin(x[0]) * ca.cos(x[1]) + p[0] ** 2,
                                                     ca.fmax(x[1], p[1]) - ca.fmin(x[2], 0), ca.atan2(x[2], x[0] + 2))])
    X, P = ca.MX.sym("x", 3), ca.MX.sym("p", 2)
    y = X
    for _ in range(4):
        y = inner(y, P) + 0.5 * y
    mid = ca.Function("mid", [X, P], [y])
    z = mid(mid(X, P), P)
    return ca.Function("nested", [X, P], [z, ca.sumsqr(z)], ["x", "p"], ["z", "s"])


def test_units_make_the_whole_files_library(tmp_path, monkeypatch):
    """Split to one function per unit, the library gives the whole file's outputs to the bit; so
    does the extra C that calls an exported Function from the last unit."""
    f = _nested()
    extra = textwrap.dedent("""
        CASADI_SYMBOL_EXPORT int probe(const casadi_real* x, const casadi_real* p, casadi_real* z, casadi_real* s,
                                       casadi_int* iw, casadi_real* w) {
          const casadi_real* arg[64] = {x, p};
          casadi_real* res[64] = {z, s};
          return nested(arg, res, iw, w, 0);
        }
        """)
    seen = []
    real_split = codegen.split_units

    def spy(*args, **kwargs):
        seen.append(real_split(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(codegen, "split_units", spy)
    monkeypatch.setattr(codegen, "SPLIT_BYTES", 10**12)
    whole = codegen.compile_functions([f, f.jacobian()], "units_probe", tmp_path / "whole", extra_c=extra)
    monkeypatch.setattr(codegen, "SPLIT_BYTES", 0)
    monkeypatch.setattr(codegen, "UNIT_BYTES", 1)
    split = codegen.compile_functions([f, f.jacobian()], "units_probe", tmp_path / "split", extra_c=extra)
    assert whole.compiled and split.compiled and whole.key == split.key
    assert len(seen) == 1 and seen[0] is not None and len(seen[0]) > 5  # only the split request was cut
    rng = np.random.default_rng(3)
    for name in ("nested", f.jacobian().name()):
        a, b = ca.external(name, str(whole.path)), ca.external(name, str(split.path))
        for _ in range(5):
            args = [rng.normal(size=a.sparsity_in(i).shape) for i in range(a.n_in())]
            for ra, rb in zip(a.call(args), b.call(args)):
                assert np.array_equal(np.asarray(ra), np.asarray(rb), equal_nan=True), name
    x, p = rng.normal(size=3), rng.normal(size=2)
    assert np.array_equal(_probe(whole.path, x, p), _probe(split.path, x, p))
    assert np.array_equal(_probe(split.path, x, p)[:3], np.asarray(f(x, p)[0]).ravel())


def _probe(path, x, p) -> np.ndarray:
    """The extra C's ``probe`` (it calls ``nested``) through ctypes: z and s."""
    lib = ctypes.CDLL(str(path))
    sizes = [ctypes.c_longlong() for _ in range(4)]
    lib.nested_work(*[ctypes.byref(v) for v in sizes])
    iw, w = np.zeros(max(sizes[2].value, 1), np.int64), np.zeros(max(sizes[3].value, 1))
    z, s = np.zeros(3), np.zeros(1)
    ptr = lambda a: a.ctypes.data_as(ctypes.c_void_p)  # noqa: E731
    assert lib.probe(ptr(np.ascontiguousarray(x)), ptr(np.ascontiguousarray(p)), ptr(z), ptr(s), ptr(iw), ptr(w)) == 0
    return np.concatenate([z, s])


@pytest.mark.parametrize("law", ["proposed", "pid"])
def test_a_split_compiled_loop_runs_the_whole_loops_trajectory(tmp_path, monkeypatch, law):
    """The compiled closed loop (its hand-written chunk loop in extra_c calls the generated
    ``period``) cut into units: Case 3 through its pulse gives the same trajectory to the bit."""
    sc = load_scenario("case3", ["duration_s=11"])
    runs = []
    for name, split_bytes in (("whole", 10**12), ("split", 0)):
        monkeypatch.setenv("QUADLOAD_CACHE", str(tmp_path / name))
        monkeypatch.setattr(codegen, "SPLIT_BYTES", split_bytes)
        monkeypatch.setattr(codegen, "UNIT_BYTES", 40_000)
        runs.append(rollout(sc, law))
    a, b = (r.trajectory for r in runs)
    assert runs[0].engine == runs[1].engine == "compiled"
    assert a.status is b.status and a.reason == b.reason
    for name in ("t", "state", "obs", "force_command", "rotor_command", "cable_tension"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert len(list((tmp_path / "split").glob("*.so"))) == 1 and not list((tmp_path / "split").glob(".*"))


def test_a_failing_unit_falls_back_as_a_failing_whole_file_does(tmp_path, monkeypatch, capsys):
    """A compiler error in one unit: the same reason, warning and VM fallback as the whole file's
    compile gives, and no library in the cache."""
    cc = _fake_compiler(tmp_path, """
        src = [a for a in argv if a.endswith('.c')]
        if src and ('_u1.c' in src[0] or '-c' not in argv):
            sys.exit('units_probe.c:1: error: no such header')
        out = argv[argv.index('-o') + 1]
        open(out, 'w').write('object')
        """)
    monkeypatch.setattr(errors, "_WARNED", set())
    f = _nested()
    arts = []
    for name, split_bytes in (("whole", 10**12), ("split", 0)):
        monkeypatch.setattr(codegen, "SPLIT_BYTES", split_bytes)
        monkeypatch.setattr(codegen, "UNIT_BYTES", 1)
        arts.append(codegen.compile_functions([f], "units_probe", tmp_path / name, compiler=cc))
    whole, split = arts
    assert not whole.compiled and not split.compiled
    assert whole.reason == split.reason == f"'{cc}' failed: units_probe.c:1: error: no such header"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such header" in err[0] and "virtual machine" in err[0]  # the same message, once
    for name in ("whole", "split"):
        assert not list((tmp_path / name).iterdir())  # no library, no temporary directory


def test_ctrl_c_during_unit_compiles_kills_them_and_leaves_no_file(tmp_path, monkeypatch):
    """Ctrl-C while two units compile: KeyboardInterrupt propagates (the CLI's exit 130), the
    compilers are gone with the children they started (as gcc starts cc1, which holds its pipes:
    killing the driver alone left the interrupt waiting on them for the whole compile), the cache
    holds neither a library nor a temporary directory."""
    pids = tmp_path / "pids"
    pids.mkdir()
    cc = _fake_compiler(tmp_path, f"""
        import subprocess
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])  # inherits the pipes
        open(os.path.join({str(pids)!r}, str(os.getpid())), 'w').close()
        open(os.path.join({str(pids)!r}, "child-" + str(child.pid)), 'w').close()
        time.sleep(60)
        """)
    monkeypatch.setattr(codegen, "SPLIT_BYTES", 0)
    monkeypatch.setattr(codegen, "UNIT_BYTES", 1)
    monkeypatch.setenv("QUADLOAD_COMPILE_JOBS", "2")
    main = threading.main_thread().ident

    def interrupt_when_both_run():
        for _ in range(600):
            if len(list(pids.iterdir())) >= 4:
                break
            threading.Event().wait(0.05)
        signal.pthread_kill(main, signal.SIGINT)

    cache = tmp_path / "cache"
    threading.Thread(target=interrupt_when_both_run, daemon=True).start()
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        codegen.compile_functions([_nested()], "units_probe", cache, compiler=cc)
    assert time.monotonic() - t0 < 30  # not the 60 s the children sleep: they were killed, not waited for
    started = [int(p.name.removeprefix("child-")) for p in pids.iterdir()]
    assert len(started) == 4  # two at once (QUADLOAD_COMPILE_JOBS) and their children, the others never started
    for pid in started:
        assert _gone(pid), pid
    assert not list(cache.iterdir())


def _gone(pid: int) -> bool:
    """No such process, or a zombie (killed; the orphaned child waits for init to reap it)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def test_runs_come_back_in_order_with_their_words():
    """More commands than jobs: each one's exit code and stderr, in the order given."""
    argvs = [[sys.executable, "-c", f"import sys, time; time.sleep({0.3 * (3 - i)}); sys.exit('unit {i}' if {i} % 2 else 0)"]
             for i in range(4)]
    res = codegen._run_all_with_progress(argvs, "compiling test", timeout=60, jobs=2)
    assert [r.returncode for r in res] == [0, 1, 0, 1]
    assert [r.stderr.strip() for r in res] == ["", "unit 1", "", "unit 3"]


def test_compile_jobs_reads_the_environment(monkeypatch):
    monkeypatch.setenv("QUADLOAD_COMPILE_JOBS", "3")
    assert codegen.compile_jobs() == 3
    monkeypatch.setenv("QUADLOAD_COMPILE_JOBS", "many")
    with pytest.raises(errors.QuadloadError, match="QUADLOAD_COMPILE_JOBS"):
        codegen.compile_jobs()
    monkeypatch.delenv("QUADLOAD_COMPILE_JOBS")
    assert codegen.compile_jobs() == len(os.sched_getaffinity(0))


def test_two_processes_asking_for_one_artifact_compile_it_once(tmp_path):
    """Two processes request the same artifact at once: one compiler runs, the other process waits
    for it and loads the same library (cached), and no lock file stays in the cache."""
    log = tmp_path / "compiles.log"
    cc = _fake_compiler(tmp_path, f"""
        with open({str(log)!r}, "a") as f:
            f.write("compile\\n")
        time.sleep(4)  # longer than the other process takes to start and ask
        out = argv[argv.index("-o") + 1]
        open(out, "wb").write(b"library")
        """)
    child = textwrap.dedent(f"""
        import casadi as ca, sys
        from pathlib import Path
        from toolkit import codegen
        x = ca.SX.sym("x")
        art = codegen.compile_functions([ca.Function("lock_probe", [x], [ca.sin(x)])], "lock_probe",
                                        Path({str(tmp_path / "cache")!r}), compiler={cc!r})
        print(art.compiled, art.cached, art.path.read_bytes().decode())
        """)
    import subprocess
    env = {**os.environ, "QUADLOAD_PROGRESS": "1"}
    procs = [subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    lines = sorted(o[0].split() for o in outs)
    assert lines == [["True", "False", "library"], ["True", "True", "library"]]  # one compiled, one loaded
    assert log.read_text().count("compile") == 1
    # each says what it does: the compiler its compile, the waiter its wait (and for how long)
    (compiler_err,), (waiter_err,) = ([o[1] for o in outs if o[0].split()[1] == flag] for flag in ("False", "True"))
    assert re.search(r"quadload: compiling lock_probe \(.*\) \.\.\. [0-9.]+ s", compiler_err), compiler_err
    assert re.search(r"quadload: waiting for another process compiling lock_probe \.\.\. [0-9.]+ s", waiter_err), waiter_err
    assert "waiting" not in compiler_err
    cache = tmp_path / "cache"
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob(".*"))


def test_the_artifact_lock_excludes_and_leaves_no_file(tmp_path):
    lock = tmp_path / ".x.lock"
    inside, overlaps, waits = [], [], []

    def hold(k):
        with codegen.artifact_lock(lock, on_wait=lambda: waits.append(k)):
            if inside:
                overlaps.append(k)
            inside.append(k)
            time.sleep(0.05)
            inside.remove(k)

    threads = [threading.Thread(target=hold, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert overlaps == [] and not lock.exists()
    assert len(waits) == len(set(waits)) and 1 <= len(waits) <= 5  # once per waiter, never for a free lock
    with codegen.artifact_lock(lock, on_wait=lambda: waits.append("free")):
        pass
    assert "free" not in waits
