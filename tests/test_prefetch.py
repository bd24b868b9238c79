"""The demo's background compiles (toolkit.jobs.Prefetch): the artifacts the later steps ask for,
under the keys they ask for; stopped like Ctrl-C, without a file left half-written."""

import time

from toolkit import jobs
from toolkit.compiled import rollout
from toolkit.reproduction.claims import paper_law
from toolkit.simulation.run import scenario_for
from toolkit.simulation.scenario import load_scenario
from verification.campaign import CampaignSpec, evaluate_index


def test_prefetch_compiles_what_the_later_steps_load(tmp_path, monkeypatch):
    """After prefetch_compiles, step 3's run of a law and one sample of each step-4 campaign (other
    samples, other cases) compile nothing: the same cache keys."""
    monkeypatch.setenv("QUADLOAD_CACHE", str(tmp_path))
    jobs.prefetch_compiles(["pid"], [])
    made = sorted(p.name for p in tmp_path.glob("*.so"))
    stems = {name.rsplit("_", 1)[0] for name in made}
    assert {"loop_pid_law", f"ode_design_{paper_law()}", f"monitor_design_{paper_law()}"} <= stems
    assert sum(s.startswith(f"loop_{paper_law()}") for s in stems) == 1  # the multibody campaign's loop, with its monitors
    rollout(scenario_for(load_scenario("case3", ["duration_s=0.5"]), "multibody"), "pid")
    for plant in ("design", "multibody"):
        evaluate_index(CampaignSpec(case="case2", controller=paper_law(), plant=plant, seed=0, samples=4), 3)
    assert sorted(p.name for p in tmp_path.glob("*.so")) == made
    # the demo's background process (this checkout's toolkit, whatever its working directory) runs
    # the same calls to the end: with everything cached it only loads, and exits 0
    monkeypatch.chdir(tmp_path)
    pf = jobs.Prefetch(["pid"], [])
    assert pf.proc.wait(timeout=300) == 0
    assert sorted(p.name for p in tmp_path.glob("*.so")) == made


def test_closing_the_prefetch_stops_it_without_leftovers(tmp_path, monkeypatch):
    """Closed while it works (the demo ended, failed or was interrupted): the process is gone and
    the cache holds no temporary directory (an interrupted compile's is removed with it:
    tests/test_codegen_units.py)."""
    monkeypatch.setenv("QUADLOAD_CACHE", str(tmp_path))
    with jobs.Prefetch(["pid", "lqr"], []) as pf:
        time.sleep(1.0)
        assert pf.proc.poll() is None  # still building or compiling
    assert pf.proc.returncode is not None
    assert not list(tmp_path.glob(".*"))
