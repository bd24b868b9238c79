"""Progress on stderr: a bar on a terminal, plain lines in a log, none with QUADLOAD_PROGRESS=0."""

import time

from toolkit import progress
from verification.campaign import progress_bar


def _count_in_a_log(capsys, monkeypatch, steps: int, every_s: float, interval_s: float) -> list[str]:
    monkeypatch.delenv(progress.PROGRESS_ENV, raising=False)
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", interval_s)
    assert progress.mode() == "lines"  # capsys's stderr is not a terminal
    with progress.bar("probe", steps, unit="step", leave=True) as b:
        for _ in range(steps):
            time.sleep(every_s)
            b.update(1)
    return capsys.readouterr().err.splitlines()


def test_a_log_gets_plain_lines_the_first_the_last_and_one_per_interval(capsys, monkeypatch):
    lines = _count_in_a_log(capsys, monkeypatch, steps=12, every_s=0.05, interval_s=0.2)
    assert all("\r" not in ln and ln.startswith("probe:") for ln in lines)
    assert "0/12" in lines[0] and "12/12" in lines[-1]
    # 0.6 s of work at one line per 0.2 s: the first, two or three in between (the bar refreshes
    # every 0.5 s at most), the last; never a line per step
    assert 3 <= len(lines) <= 6, lines


def test_an_interrupted_count_leaves_its_last_state_in_the_log(capsys, monkeypatch):
    monkeypatch.delenv(progress.PROGRESS_ENV, raising=False)
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 3600.0)
    try:
        with progress.bar("probe", 10, unit="step") as b:  # leave=False: a terminal erases it, a log keeps it
            b.update(4)
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and "0/10" in lines[0] and "4/10" in lines[1]


def test_campaign_progress_is_the_same_display(capsys, monkeypatch):
    monkeypatch.delenv(progress.PROGRESS_ENV, raising=False)
    show = progress_bar("verify probe", 3)
    for done in (1, 2, 3):
        show(done, 3)
    lines = capsys.readouterr().err.splitlines()
    assert "0/3" in lines[0] and "3/3" in lines[-1] and "rollout" in lines[-1]


def test_quadload_progress_0_shows_nothing(capsys, monkeypatch):
    monkeypatch.setenv(progress.PROGRESS_ENV, "0")
    with progress.bar("probe", 5) as b:
        b.update(5)
    assert capsys.readouterr().err == ""
