"""explorer/supervisor.py with real child processes (small `python -c` loops): the stop order
it promises (reverse of start, one after the other, SIGKILL for a child that ignores SIGINT),
restarts counted within each child's budget, a name started again after it exited, `env=`, and
children that die with their supervisor even when it is SIGKILLed. What is checked is counted
(lines the children write, exit codes, processes left), never how long something took."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from explorer.supervisor import Supervisor

ROOT = Path(__file__).parents[1]
POLL_S = 0.05
BOUND_S = 30.0  # a bound on waiting for what must happen, not a measured time

# A child that says it is up, then on SIGINT writes that it stopped and exits 0.
STOPS_ON_SIGINT = """
import signal, sys, time
name, path = sys.argv[1], sys.argv[2]
def down(*_):
    with open(path, "a") as f:
        f.write(f"down {name}\\n")
    sys.exit(0)
signal.signal(signal.SIGINT, down)
with open(path, "a") as f:
    f.write(f"up {name}\\n")
while True:
    time.sleep(0.05)
"""
IGNORES_SIGINT = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
with open(sys.argv[2], "a") as f:
    f.write(f"up {sys.argv[1]}\\n")
while True:
    time.sleep(0.05)
"""
# A child that counts its start in a file and exits with the given code.
COUNTS_AND_EXITS = """
import sys
with open(sys.argv[1], "a") as f:
    f.write("start\\n")
sys.exit(int(sys.argv[2]))
"""


def _py(code: str, *args: object) -> list[str]:
    return [sys.executable, "-c", code, *map(str, args)]


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def _until(predicate, what: str):
    deadline = time.monotonic() + BOUND_S
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(POLL_S)
    raise AssertionError(f"not within {BOUND_S:.0f} s: {what}")


def test_children_stop_in_reverse_start_order_one_after_the_other(tmp_path):
    events = tmp_path / "events"
    names = ["router", "map", "perceive", "inspector"]
    with Supervisor(stop_timeout_s=BOUND_S) as sup:
        for name in names:
            sup.start(name, _py(STOPS_ON_SIGINT, name, events))
        _until(lambda: len(_lines(events)) == len(names), "every child up")
        assert sup.died() == []
    # Each got its SIGINT only once the one started after it had exited.
    lines = _lines(events)
    assert sorted(lines[: len(names)]) == sorted(f"up {n}" for n in names)  # they start side by side
    assert lines[len(names) :] == [f"down {n}" for n in reversed(names)]
    assert [sup.returncode(n) for n in names] == [0] * len(names)


def test_a_child_that_ignores_sigint_is_killed_and_the_others_still_stop(tmp_path):
    events = tmp_path / "events"
    sup = Supervisor(stop_timeout_s=0.5)
    sup.start("first", _py(STOPS_ON_SIGINT, "first", events))
    sup.start("stubborn", _py(IGNORES_SIGINT, "stubborn", events))
    _until(lambda: len(_lines(events)) == 2, "both children up")
    sup.stop_all()
    assert sup.returncode("stubborn") == -signal.SIGKILL
    assert sup.returncode("first") == 0 and _lines(events)[-1] == "down first"


def test_a_dead_child_is_restarted_and_counted_within_its_budget(tmp_path):
    starts = tmp_path / "starts"
    with Supervisor() as sup:
        sup.start("crashy", _py(COUNTS_AND_EXITS, starts, 3), max_restarts=2)
        sup.start("replay", _py(COUNTS_AND_EXITS, tmp_path / "replay", 0))
        sup.start("steady", _py(STOPS_ON_SIGINT, "steady", tmp_path / "steady"))
        restarted = []
        for _ in range(3):
            assert sup.proc("crashy").wait(timeout=BOUND_S) == 3
            sup.proc("replay").wait(timeout=BOUND_S)
            # exited non-zero: died; exited 0 but allowed to finish: not; still running: not
            assert sup.died(may_finish=("replay",)) == ["crashy"]
            restarted.append(sup.restart("crashy"))
        assert restarted == [True, True, False]
        assert sup.children["crashy"].restarts == 2
        assert sup.died() == ["crashy", "replay"]  # without may_finish, a child that ended at all
    assert len(_lines(starts)) == 3  # the first start and two restarts, no more


def test_a_name_started_again_appends_its_log_keeps_its_stop_place_and_gets_env(tmp_path):
    events, log = tmp_path / "events", tmp_path / "node.log"
    prints_env = (
        "import os; print('var', os.environ['PERSEPHONE_SUPERVISOR_TEST'], 'path' in {k.lower() for k in os.environ})"
    )
    with Supervisor(stop_timeout_s=BOUND_S) as sup:
        sup.start("node", _py(prints_env), log=log, env={"PERSEPHONE_SUPERVISOR_TEST": "one"})
        sup.start("last", _py(STOPS_ON_SIGINT, "last", events))
        assert sup.proc("node").wait(timeout=BOUND_S) == 0
        with pytest.raises(ValueError, match="still running"):
            sup.start("last", _py(STOPS_ON_SIGINT, "last", events))
        sup.start("node", _py(STOPS_ON_SIGINT, "node", events))
        sup.start("node-env", _py(prints_env), log=tmp_path / "env.log", env={"PERSEPHONE_SUPERVISOR_TEST": "two"})
        _until(lambda: len(_lines(events)) == 2, "both up")
        assert sup.proc("node-env").wait(timeout=BOUND_S) == 0
    # "node" was started first: it stops last, after "last", though it was started again after it
    assert _lines(events)[-2:] == ["down last", "down node"]
    assert _lines(log) == ["var one True"]  # the second start (no log) did not truncate it
    assert _lines(tmp_path / "env.log") == ["var two True"]  # env= adds to the environment


# A supervisor in a process of its own: two children, and a child that supervises one of its own
# (serve and its nodes); it prints every pid below it, then waits to be killed.
PARENT = """
import sys, time
from explorer.supervisor import Supervisor
loop = "import time\\nwhile True: time.sleep(0.05)"
nested = (
    "import sys, time\\nfrom explorer.supervisor import Supervisor\\n"
    "sup = Supervisor()\\nsup.start('leaf', [sys.executable, '-c', %r])\\ntime.sleep(600)\\n" % loop
)
sup = Supervisor()
pids = [sup.start(n, [sys.executable, "-c", loop]).pid for n in ("a", "b")]
middle = sup.start("middle", [sys.executable, "-c", nested])
pids.append(middle.pid)
print(" ".join(map(str, pids)), flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def test_children_and_theirs_die_with_a_supervisor_killed_by_sigkill():
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    parent = subprocess.Popen([sys.executable, "-c", PARENT], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    below: list[int] = []
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        middle = psutil.Process(pids[-1])
        leaf = _until(lambda: middle.children(), "the nested supervisor's child started")[0].pid
        below = [*pids, leaf]
        assert len(below) == 4 and all(_alive(p) for p in below)
        os.kill(parent.pid, signal.SIGKILL)
        assert parent.wait(timeout=BOUND_S) == -signal.SIGKILL
        _until(lambda: not any(_alive(p) for p in below), f"no process of {below} left")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for pid in below:  # what a failure left behind (these pids are this test's own children)
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
