"""The harvest processes running on this machine: one small claim file per process.

A process that shares the machine's cores with other harvests claims its place with a file under
the cache directory (`$HARVEST_CACHE/running-harvests/<host>-<pid>.claim`, holding its host, PID,
the kernel's start time of that PID and its parent's PID). The count of live claims is what
harvest_tasks.threads divides the cores by. A harvest that started harvests of its own (a
benchmark timing `harvest run`s, a served deployment and its flow runs) waits on them: they
count, it does not. A claim goes when its process exits (atexit). A process killed with SIGKILL
cannot remove its file, so a claim counts only while its PID runs the process that wrote it: a
dead PID's claim, or one whose PID the kernel has given to another process since (another start
time), is stale and is removed by whoever counts next. Claims of other hosts (a cache folder on a
network share, or a volume shared by containers with PID namespaces of their own) are neither
counted nor removed: their PIDs mean nothing here.

Nothing here may fail a harvest: where the folder cannot be written, the process simply holds no
claim and keeps the cores to itself, as a process that takes no part does.
"""

from __future__ import annotations

import atexit
import json
import os
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path

from harvest_tasks.cache_dir import cache_root

CLAIMS_FOLDER = "running-harvests"
SUFFIX = ".claim"


@dataclass(frozen=True)
class Claim:
    """One process's claim: where it runs, its PID, that PID's start time (None where the
    system does not say) and the PID of the process that started it."""

    host: str
    pid: int
    started: str | None
    parent: int | None = None


def claims_dir() -> Path:
    """The folder of the claims, in Harvest's cache directory (not created here: a process that
    cannot write it holds no claim)."""
    return cache_root(create=False) / CLAIMS_FOLDER


def process_stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat from the third on (state, parent, ..., start time), or None
    where /proc does not have them (no such process, or not Linux)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # The command name (field 2) is in parentheses and may hold spaces: split after its end.
    return stat[stat.rindex(")") + 2:].split()


def process_start(pid: int) -> str | None:
    """The kernel's start time of process `pid` (clock ticks since boot, field 22 of its stat),
    which tells a PID's process from a later one given the same PID; None where unknown."""
    fields = process_stat(pid)
    return None if fields is None else fields[19]


def pid_exists(pid: int) -> bool:
    """Whether some process has this PID (signal 0 probes without signalling)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    return True


def this_process() -> Claim:
    pid = os.getpid()
    return Claim(socket.gethostname(), pid, process_start(pid), os.getppid())


def claim_path(claim: Claim, directory: Path) -> Path:
    return directory / f"{claim.host}-{claim.pid}{SUFFIX}"


def is_live(claim: Claim) -> bool:
    """Whether the process that wrote `claim` (on this host) still runs: its PID exists, is no
    zombie (a process killed and not yet reaped by its parent) and, where the system says, was
    started at the same time."""
    if not pid_exists(claim.pid):
        return False
    fields = process_stat(claim.pid)
    if fields is None:
        return True
    return fields[0] != "Z" and claim.started in (None, fields[19])


def write_claim(claim: Claim, directory: Path) -> Path:
    """Write `claim` whole or not at all (a reader never sees half a file)."""
    directory.mkdir(parents=True, exist_ok=True)
    path = claim_path(claim, directory)
    fd, temporary = tempfile.mkstemp(dir=directory, prefix=".", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # readable by every user's harvests, where they share a cache folder
        with os.fdopen(fd, "w") as f:
            json.dump({"host": claim.host, "pid": claim.pid, "started": claim.started, "parent": claim.parent}, f)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def read_claim(path: Path) -> Claim | None:
    """The claim in `path`; None for a file that is gone or is no claim."""
    try:
        fields = json.loads(path.read_text())
        parent = fields.get("parent")
        return Claim(str(fields["host"]), int(fields["pid"]), fields.get("started"),
                     None if parent is None else int(parent))
    except (OSError, ValueError, KeyError, TypeError):
        return None


# The claim this process holds: (its PID, its file). The PID tells a forked child, which inherits
# this module's state but not the claim, that the claim is its parent's.
_held: tuple[int, Path] | None = None


def take_claim() -> bool:
    """Claim this process's place among the machine's harvests until it exits; True if it holds
    one (now or already), False where the claims folder cannot be written."""
    global _held
    if holds_claim():
        return True
    try:
        path = write_claim(this_process(), claims_dir())
    except OSError:
        return False
    _held = (os.getpid(), path)
    return True


def holds_claim() -> bool:
    return _held is not None and _held[0] == os.getpid()


def release_claim() -> None:
    """Remove this process's claim, if it holds one."""
    global _held
    if holds_claim():
        _held[1].unlink(missing_ok=True)
        _held = None


# Registered once, at import: a forked child inherits the handler, which releases its own claim.
atexit.register(release_claim)


def live_claims(directory: Path) -> list[Claim]:
    """The live claims of this host in `directory`; stale ones of this host are removed."""
    host, live = socket.gethostname(), []
    for path in directory.glob(f"*{SUFFIX}"):
        claim = read_claim(path)
        if claim is not None and claim.host != host:
            continue
        if claim is not None and is_live(claim):
            live.append(claim)
        else:
            remove_stale(path)
    return live


def remove_stale(path: Path) -> None:
    """Remove a stale claim; one that cannot be removed (another user's, in a shared cache
    folder) is left for its owner's harvests, and still not counted."""
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def harvests_at_work(claims: list[Claim]) -> list[Claim]:
    """The claims of processes that do the work: those with no live claim among their children."""
    parents = {claim.parent for claim in claims}
    return [claim for claim in claims if claim.pid not in parents]


def renew_claim() -> None:
    """Write this process's claim again if it was removed from outside (a cleared cache, or a
    counter that read the stale claim of this PID's previous process as this one was writing)."""
    if holds_claim() and not _held[1].exists():
        try:
            write_claim(this_process(), _held[1].parent)
        except OSError:
            pass


def running_harvests() -> int:
    """How many harvest processes at work hold a live claim on this machine, this one included
    where it holds one (0 where none does, or the folder cannot be read)."""
    renew_claim()
    try:
        return len(harvests_at_work(live_claims(claims_dir())))
    except OSError:
        return int(holds_claim())
