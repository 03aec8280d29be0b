"""Harvests on one machine share its cores: the claims of running harvest processes
(harvest_tasks.claims) and the thread count harvest_tasks.threads derives from them."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from harvest_tasks import claims, threads
from harvest_tasks.claims import Claim
from tests.conftest import REPO_ROOT

REPO = REPO_ROOT

# A process that claims its place as `harvest` does, says where, then waits for a line on stdin.
CLAIMING = ("import sys; from harvest_tasks import claims, threads; threads.share_cores(); "
            "print(claims._held[1], flush=True); sys.stdin.readline()")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache of this test's own, this process taking no part until a test makes it."""
    monkeypatch.setenv("HARVEST_CACHE", str(tmp_path / "cache"))
    # Set first so that each is restored after the test (unset where it was), whatever it sets.
    monkeypatch.setenv(threads.SHARE_ENV, "0")
    for name in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT"):
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    yield claims.claims_dir()
    claims.release_claim()


@pytest.fixture
def sleepers():
    """start(n): n live processes that are no harvest (their PIDs stand for other harvests)."""
    started = []

    def start(n: int) -> list[subprocess.Popen]:
        more = [subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
                for _ in range(n)]
        started.extend(more)
        return more

    yield start
    for process in started:
        process.kill()
        process.wait()


def fake_claim(directory: Path, pid: int, parent: int | None = None, host: str | None = None,
               started: str | None = "") -> Path:
    """A claim for `pid` as its process would write it (its real start time unless given)."""
    start = claims.process_start(pid) if started == "" else started
    return claims.write_claim(Claim(host or socket.gethostname(), pid, start, parent), directory)


def dead_pid() -> int:
    """The PID of a process that has exited."""
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def claiming_process(cache_dir: Path) -> tuple[subprocess.Popen, Path]:
    """A subprocess that has claimed its place in `cache_dir`'s cache, and its claim's path."""
    env = {**os.environ, "HARVEST_CACHE": str(cache_dir.parent)}
    process = subprocess.Popen([sys.executable, "-c", CLAIMING], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                               text=True, cwd=REPO, env=env)
    return process, Path(process.stdout.readline().strip())


def test_live_claims_are_counted(cache, sleepers):
    for process in sleepers(3):
        fake_claim(cache, process.pid)
    assert claims.running_harvests() == 3
    assert claims.take_claim()
    assert claims.running_harvests() == 4


def test_stale_claims_of_dead_pids_are_ignored_and_removed(cache, sleepers):
    live = fake_claim(cache, sleepers(1)[0].pid)
    dead = fake_claim(cache, dead_pid())
    assert claims.running_harvests() == 1
    assert live.exists() and not dead.exists()


def test_a_claim_whose_pid_another_process_has_since_is_stale(cache, sleepers):
    pid = sleepers(1)[0].pid
    reused = fake_claim(cache, pid, started="1")  # written by an earlier process of the same PID
    assert claims.running_harvests() == 0
    assert not reused.exists()


def test_files_that_are_no_claim_are_removed(cache, sleepers):
    cache.mkdir(parents=True)
    (cache / "half.claim").write_text('{"host": ')
    fake_claim(cache, sleepers(1)[0].pid)
    assert claims.running_harvests() == 1
    assert not (cache / "half.claim").exists()


def test_claims_of_other_hosts_are_neither_counted_nor_removed(cache):
    other = fake_claim(cache, dead_pid(), host="another-machine", started=None)
    assert claims.running_harvests() == 0
    assert other.exists()


def test_a_harvest_waiting_on_harvests_it_started_does_not_count(cache, sleepers):
    parent, child, other = (process.pid for process in sleepers(3))
    fake_claim(cache, parent)
    fake_claim(cache, child, parent=parent)
    fake_claim(cache, other)
    assert claims.running_harvests() == 2


def test_a_claim_removed_from_outside_is_written_again(cache):
    assert claims.take_claim()
    claims._held[1].unlink()
    assert claims.running_harvests() == 1
    assert json.loads(claims._held[1].read_text())["pid"] == os.getpid()


def test_the_claim_goes_when_its_process_exits(cache):
    process, path = claiming_process(cache)
    assert path.exists()
    assert claims.running_harvests() == 1
    process.communicate("exit\n")
    assert process.returncode == 0
    assert not path.exists()


@pytest.mark.parametrize("reaped", [True, False])
def test_the_claim_of_a_process_killed_with_sigkill_is_stale(cache, reaped):
    process, path = claiming_process(cache)
    assert claims.running_harvests() == 1
    process.send_signal(signal.SIGKILL)
    # Not reaped, the killed process stays a zombie, whose PID still answers.
    os.waitid(os.P_PID, process.pid, os.WEXITED | (0 if reaped else os.WNOWAIT))
    assert path.exists()  # it could not remove it
    assert claims.running_harvests() == 0
    assert not path.exists()
    process.wait()


@pytest.mark.slow
def test_the_harvest_command_claims_its_place_and_gives_it_back(cache):
    env = {**os.environ, "HARVEST_CACHE": str(cache.parent)}
    code = ("import sys; from harvest_tasks import claims; import flows.cli as cli; "
            "cli.main = lambda: print(claims.running_harvests(), flush=True); cli.entry()")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env, check=True)
    assert done.stdout.strip() == "1"
    assert list(cache.glob("*.claim")) == []


def test_threads_split_the_cores_among_tasks_and_processes():
    assert threads.threads_per_task(2, cores=16, processes=1) == 8
    assert threads.threads_per_task(2, cores=16, processes=2) == 4
    assert threads.threads_per_task(1, cores=16, processes=3) == 5
    assert threads.threads_per_task(2, cores=2, processes=2) == 1  # at least one
    assert threads.threads_per_task(1, cores=2, processes=0) == 2


def test_a_process_that_takes_part_divides_by_the_harvests_running(cache, sleepers):
    for process in sleepers(2):
        fake_claim(cache, process.pid)
    assert threads.harvests_running() == 1  # takes no part: the cores are its own
    threads.share_cores()
    assert threads.harvests_running() == 3
    torch = pytest.importorskip("torch")
    previous = torch.get_num_threads()
    try:
        assert threads.threads_for_tasks(1) == threads.threads_per_task(1, processes=3)
        assert torch.get_num_threads() == threads.threads_per_task(1, processes=3)
    finally:
        torch.set_num_threads(previous)


def test_a_process_started_by_one_that_takes_part_claims_when_it_decides_its_threads(cache, monkeypatch):
    monkeypatch.setenv(threads.SHARE_ENV, "1")  # inherited from its parent
    assert not claims.holds_claim()
    assert threads.harvests_running() == 1
    assert claims.holds_claim()


def test_a_harvest_leaves_openmps_wait_policy_as_it_finds_it(cache, monkeypatch):
    threads.share_cores()
    assert "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ
    claims.release_claim()
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    threads.share_cores()
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
