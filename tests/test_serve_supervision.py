"""`capstan serve`'s restart policy, on real (tiny) child processes: a child that dies is
started again after its backoff, and the supervisor gives up after repeated fast crashes."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from services.cli.serve import RestartPolicy, Stack
from services.settings import get_settings
from tests.badinput.support import wait_for


def test_backoff_doubles_per_fast_crash_and_a_long_run_starts_afresh() -> None:
    policy = RestartPolicy(initial_backoff_s=1, max_backoff_s=5, fast_crash_s=30,
                           max_fast_crashes=4)  # fmt: skip
    assert [policy.backoff_s(n) for n in range(1, 6)] == [1, 2, 4, 5, 5]
    assert policy.fast_crashes_after(2, ran_s=29.9) == 3
    assert policy.fast_crashes_after(3, ran_s=30.0) == 0  # ran long enough: a fresh count
    assert policy.backoff_s(policy.fast_crashes_after(3, ran_s=300)) == 1
    assert not policy.gives_up(3) and policy.gives_up(4)


def _stack(policy: RestartPolicy) -> Stack:
    return Stack(get_settings(), 0, 0, quiet=True, restart_policy=policy)


def test_a_child_that_keeps_crashing_is_restarted_then_given_up_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    starts = tmp_path / "starts"
    crash = f"open({str(starts)!r}, 'a').write('x'); raise SystemExit(3)"
    stack = _stack(RestartPolicy(initial_backoff_s=0.01, max_backoff_s=0.05, max_fast_crashes=3))
    stack._spawn("flaky", [sys.executable, "-c", crash])
    try:
        wait_for(lambda: not stack.supervise_once(), 30, "the supervisor to give up")
        assert starts.read_text() == "xxx"  # the first start and two restarts
        err = capsys.readouterr().err
        assert err.count("flaky exited unexpectedly (code 3)") == 2
        assert err.count("flaky restarted (pid ") == 2
        assert "flaky exited (code 3) 3 times in a row within 30 s of starting; giving up" in err
    finally:
        stack.stop()


def test_a_child_that_stays_up_is_left_alone_and_stopped_with_sigterm(tmp_path: Path) -> None:
    stack = _stack(RestartPolicy(initial_backoff_s=0.01))
    child = stack._spawn("steady", [sys.executable, "-c", "import time; time.sleep(60)"])
    for _ in range(5):
        assert stack.supervise_once()
    assert child.alive() and child.restart_at is None
    stack.stop(timeout_s=10)
    assert child.proc.returncode == -15  # SIGTERM, not the SIGKILL fallback
