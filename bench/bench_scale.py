"""Cost as the work grows (`harvest bench scale`, issue 30): `harvest run` as a user runs it (a
fresh process, its own temporary Prefect server, a fresh store in a temporary folder) on synthetic
keypoint sessions (`make_multiperson_session`, 5 cameras, everyone present throughout). Prints one
JSON object:

- `frames`: 2 people at each of `--frames` (three sizes, default 100, 550, 1000). Per run its wall
  time, each stage's seconds, the peak memory of its process tree and the store's bytes. Bounds:
  the marginal cost per frame of the second interval within 1.05x of the first's, for the whole
  run and for every stage; the largest run's peak memory at most 1.2x the smallest's; the store's
  marginal bytes per frame the same in both intervals within 1.05x (it grows linearly).
- `people`: `--people-frames` frames (default 200) with each of `--people` (default 2, 4, 8).
  Bound: the run's cost per person-frame (the person-frames its PS solved, the round's `present`
  flags) of the most people at most 1.2x that of the fewest.
- `resume`: the largest frames run again, killed with SIGKILL once 60 % of its PS chunks are done
  (the round's `done/ps`), then run again into the same store. Bounds: the finished store's PS
  means and persons table identical to the uninterrupted run's; the resumed run at most the
  remaining share of the uninterrupted run's wall time plus 5 s; no process of the killed run's
  tree (its process group and every descendant seen while it ran) alive afterwards.

Each bound is `{"value", "bound", "pass"}`, derived from the raw figures by `derive_frames`,
`derive_people` and `derive_resume`. With `--repeats N` each run is made N times and each figure
is the least of its N (interference on a shared machine only adds time).

    python -m bench.bench_scale [--frames 100,550,1000] [--people 2,4,8] [--people-frames 200]
                                [--repeats 1] [--chunk-frames N] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

import flows  # noqa: F401 - Prefect's analytics off before Prefect loads
from bench.bench_throughput import STAGE_LINE, person_frames

FRAMES = (100, 550, 1000)
PEOPLE = (2, 4, 8)
PEOPLE_FRAMES = 200
FRAMES_PEOPLE = 2  # people of the frames series and of the resume
CAMERAS = 5
RESUME_AT = 0.6  # share of the PS chunks done when the run is killed
MARGINAL_BOUND = 1.05
MEMORY_BOUND = 1.2
STORE_BOUND = 1.05
PERSON_FRAME_BOUND = 1.2
RESUME_SLACK_S = 5.0
POLL_S = 0.2
CLAIMS_EVERY = 5  # polls between two counts of the other harvests at work
LEFTOVER_WAIT_S = 30.0  # how long the killed run's processes get to notice and exit
PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")


# --- the run's process tree, from /proc -------------------------------------------------------


def _stat(pid: int) -> tuple[int, int, str, int] | None:
    """(parent pid, process group, state, start time in clock ticks) of a process, None if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[1]), int(fields[2]), fields[0], int(fields[19])


def _live_processes() -> dict[int, tuple[int, int, int]]:
    """{pid: (parent, process group, start time)} of every live (not zombie) process."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            stat = _stat(int(entry.name))
            if stat is not None and stat[2] != "Z":
                found[int(entry.name)] = (stat[0], stat[1], stat[3])
    return found


def descendants(pid: int, processes: dict[int, tuple[int, int, int]]) -> dict[int, int]:
    """{pid: start time} of every live descendant of `pid`."""
    children: dict[int, list[int]] = {}
    for child, (parent, _, _) in processes.items():
        children.setdefault(parent, []).append(child)
    found, todo = {}, list(children.get(pid, ()))
    while todo:
        child = todo.pop()
        found[child] = processes[child][2]
        todo.extend(children.get(child, ()))
    return found


def _rss_bytes(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_BYTES
    except (OSError, IndexError, ValueError):
        return 0


def _command_line(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def left_running(root: int, seen: dict[int, int], wait_s: float = LEFTOVER_WAIT_S) -> list[dict]:
    """The processes of a killed run still alive after `wait_s`: those of its process group (it
    was started as a session of its own) and those seen as its descendants while it ran (the same
    PID with the same start time). Each one found is killed: the benchmark started it."""
    deadline = time.monotonic() + wait_s
    while True:
        processes = _live_processes()
        alive = {pid for pid, (_, group, started) in processes.items()
                 if group == root or seen.get(pid) == started}
        alive.discard(os.getpid())
        if not alive or time.monotonic() >= deadline:
            break
        time.sleep(POLL_S)
    left = [{"pid": pid, "command": _command_line(pid)} for pid in sorted(alive)]
    for pid in alive:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return left


# --- one `harvest run` ------------------------------------------------------------------------


def other_harvests(run_pid: int) -> int:
    """The harvests at work on this machine besides the benchmark and its run (their claims,
    `harvest_tasks/claims.py`): each takes a share of the cores the run's threads and solve
    workers are sized by, so they explain a run slower than its neighbours."""
    from harvest_tasks.claims import claims_dir, harvests_at_work, live_claims

    try:
        claims = harvests_at_work(live_claims(claims_dir()))
    except OSError:
        return 0
    return sum(claim.pid not in (run_pid, os.getpid()) for claim in claims)


def tree_bytes(path: Path) -> int:
    """Bytes of every file under `path`."""
    return sum(entry.stat().st_size for entry in path.rglob("*") if entry.is_file())


def done_chunks(store: Path, session_id: str, stage: str) -> tuple[int, int]:
    """(done, total) chunks of a stage in round 0 of a store; (0, 0) before its markers exist."""
    import zarr

    try:
        done = np.asarray(zarr.open_group(str(store / f"{session_id}.zarr" / "round-0"), mode="r")[f"done/{stage}"][:])
    except Exception:  # noqa: BLE001 - a store being created or written: not there yet
        return 0, 0
    return int(done.sum()), int(done.size)


def harvest_run(session: Path, store: Path, options: tuple[str, ...] = (),
                kill_when: Callable[[], bool] | None = None, api_url: str | None = None) -> dict:
    """`harvest run SESSION --store STORE` in a fresh process, polled every POLL_S: its wall time,
    each stage's seconds and chunks computed (from its output), the peak of its process tree's
    resident memory (summed over the tree) and its own (the kernel's maximum resident set). With
    `kill_when`, the run is killed with SIGKILL once it answers True, and what is left of its tree
    is reported under `left_running` (killed too). Bare (its own temporary Prefect server) unless
    `api_url` names a running one."""
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    if api_url is not None:
        env["PREFECT_API_URL"] = api_url
    log = store.parent / f"{store.name}.log"
    with open(log, "w") as out:
        started = time.perf_counter()
        process = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", str(session), "--store", str(store),
                                    *options], stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    seen: dict[int, int] = {}
    own_start = _stat(process.pid)
    if own_start is not None:
        seen[process.pid] = own_start[3]
    peak_tree, killed_after, beside, polls = 0, None, [], 0
    try:
        while True:
            pid, status, usage = os.wait4(process.pid, os.WNOHANG)
            if pid:
                break
            if polls % CLAIMS_EVERY == 0:
                beside.append(other_harvests(process.pid))
            polls += 1
            tree = descendants(process.pid, _live_processes())
            seen.update(tree)
            peak_tree = max(peak_tree, _rss_bytes(process.pid) + sum(_rss_bytes(child) for child in tree))
            if kill_when is not None and killed_after is None and kill_when():
                seen.update(descendants(process.pid, _live_processes()))
                os.kill(process.pid, signal.SIGKILL)
                killed_after = time.perf_counter() - started
                continue
            time.sleep(POLL_S)
    except BaseException:
        process.kill()
        process.wait()
        left_running(process.pid, seen, wait_s=5.0)
        raise
    wall = time.perf_counter() - started
    process.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait again
    output = log.read_text()
    result = {"wall_s": round(wall, 2), "stage_s": {}, "chunks_computed": {},
              "peak_tree_rss_bytes": peak_tree, "peak_rss_bytes": usage.ru_maxrss * 1024,
              "other_harvests": {"mean": round(float(np.mean(beside)), 2) if beside else 0.0,
                                 "max": max(beside, default=0)}}
    for line in output.splitlines():
        match = STAGE_LINE.match(line)
        if match:
            result["stage_s"][match[1]] = float(match[4])
            result["chunks_computed"][match[1]] = int(match[2])
    if killed_after is not None:
        result["killed_after_s"] = round(killed_after, 2)
        result["processes_seen"] = len(seen)  # the tree that was checked: the run, its server, watchdog, workers
        result["left_running"] = left_running(process.pid, seen)
        return result
    if process.returncode != 0:
        raise RuntimeError(f"harvest run {session} failed ({process.returncode}): {output[-2000:]}")
    result["store_bytes"] = tree_bytes(store)
    result["zarr_bytes"] = tree_bytes(store / f"{session.name}.zarr")
    return result


def least(runs: list[dict]) -> dict:
    """One size's figures from its repeats: each the least of its runs (interference only adds)."""
    figures = {key: min(run[key] for run in runs)
               for key in ("wall_s", "peak_tree_rss_bytes", "peak_rss_bytes", "store_bytes", "zarr_bytes")}
    figures["stage_s"] = {stage: min(run["stage_s"][stage] for run in runs) for stage in runs[0]["stage_s"]}
    for key in ("person_frames",):
        if key in runs[0]:
            figures[key] = runs[0][key]
    return figures


# --- the bounds, from the raw figures ---------------------------------------------------------


def check(value: float | None, bound: float, passed: bool) -> dict:
    return {"value": None if value is None else round(value, 4), "bound": bound, "pass": bool(passed)}


def growth(frames: list[int], values: list[float], bound: float) -> dict:
    """The marginal cost per frame of the second interval over that of the first, against `bound`.
    A first interval that cost nothing or less (noise around a constant) has no ratio: it passes
    only if the second did not cost more per frame either."""
    first = (values[1] - values[0]) / (frames[1] - frames[0])
    second = (values[2] - values[1]) / (frames[2] - frames[1])
    result = {"per_frame": [first, second]}
    if first <= 0:
        result.update(check(None, bound, second <= 0))
    else:
        result.update(check(second / first, bound, second / first <= bound))
    # What the largest run took beyond the first interval's pace, extended with the bound's slack.
    result["excess"] = values[2] - (values[1] + bound * max(first, 0.0) * (frames[2] - frames[1]))
    return result


def derive_frames(sizes: list[int], figures: list[dict]) -> dict:
    """The frames series' bounds from its figures (one per size, in order of `sizes`)."""
    walls = [run["wall_s"] for run in figures]
    stages = list(figures[0]["stage_s"])
    marginal = {"run": growth(sizes, walls, MARGINAL_BOUND)}
    for stage in stages:
        marginal[stage] = growth(sizes, [run["stage_s"][stage] for run in figures], MARGINAL_BOUND)
    memory = figures[-1]["peak_tree_rss_bytes"] / figures[0]["peak_tree_rss_bytes"]
    store = growth(sizes, [run["store_bytes"] for run in figures], STORE_BOUND)
    store_linear = store["value"] is not None and 1 / STORE_BOUND <= store["value"] <= STORE_BOUND
    return {
        "marginal_per_frame": marginal,
        "peak_memory": {**check(memory, MEMORY_BOUND, memory <= MEMORY_BOUND),
                        "own_process_ratio": round(figures[-1]["peak_rss_bytes"] / figures[0]["peak_rss_bytes"], 4)},
        "store_linear": {**store, "pass": bool(store_linear)},
    }


def derive_people(people: list[int], figures: list[dict]) -> dict:
    """The people series' bound: the cost per person-frame of the most people over the fewest's;
    each stage's ratio beside it, as information."""
    def per_person_frame(run: dict, seconds: float) -> float:
        return seconds / run["person_frames"]

    fewest, most = figures[0], figures[-1]
    ratio = per_person_frame(most, most["wall_s"]) / per_person_frame(fewest, fewest["wall_s"])
    stages = {stage: round(per_person_frame(most, most["stage_s"][stage])
                           / per_person_frame(fewest, fewest["stage_s"][stage]), 4)
              for stage in fewest["stage_s"] if fewest["stage_s"][stage] > 0}
    return {"per_person_frame": {**check(ratio, PERSON_FRAME_BOUND, ratio <= PERSON_FRAME_BOUND),
                                 "people": [people[0], people[-1]],
                                 "s": [round(per_person_frame(run, run["wall_s"]), 5) for run in figures]},
            "stage_ratios": stages}


def derive_resume(reference: dict, killed: dict, resumed: dict, done_at_kill: int, chunks: int,
                  identical: bool) -> dict:
    """The resume's bounds: identical results, the resumed run within the remaining share of the
    uninterrupted run plus RESUME_SLACK_S, nothing of the killed run left running, and the PS
    chunks done before the kill not computed again."""
    remaining = 1 - done_at_kill / chunks
    allowed = remaining * reference["wall_s"] + RESUME_SLACK_S
    return {
        "identical": {"value": bool(identical), "bound": True, "pass": bool(identical)},
        "resume_cost": {**check(resumed["wall_s"], round(allowed, 2), resumed["wall_s"] <= allowed),
                        "remaining_share": round(remaining, 4)},
        "nothing_left_running": check(len(killed["left_running"]), 0, not killed["left_running"]),
        "done_chunks_kept": check(resumed["chunks_computed"].get("ps"), chunks - done_at_kill,
                                  resumed["chunks_computed"].get("ps") == chunks - done_at_kill),
    }


# --- the series -------------------------------------------------------------------------------


def write_session(root: Path, frames: int, people: int) -> Path:
    from harvest_tasks.synthetic.multiperson import make_multiperson_session

    return make_multiperson_session(root / f"keypoints-{frames}f-{people}p", num_frames=frames, num_people=people,
                                    form="keypoints", seed=0, cameras=CAMERAS,
                                    present=[(0, frames)] * people).path


def same_results(first: Path, second: Path, session_id: str) -> dict:
    """Whether two finished stores hold the same PS means and persons table, and which of their
    round-0 arrays differ at all (`bench.store_digests`)."""
    import zarr

    from bench.store_digests import array_digests

    rounds = [zarr.open_group(str(store / f"{session_id}.zarr" / "round-0"), mode="r") for store in (first, second)]
    means, persons = (np.array_equal(np.asarray(rounds[0][name][...]), np.asarray(rounds[1][name][...]), equal_nan=True)
                      for name in ("mean", "persons"))
    digests = [array_digests(group) for group in rounds]
    differing = sorted(name for name in digests[0].keys() | digests[1].keys()
                       if digests[0].get(name) != digests[1].get(name))
    return {"identical": bool(means and persons), "means_identical": bool(means), "persons_identical": bool(persons),
            "arrays_differing": differing}


def bench_scale(frames: tuple[int, ...] = FRAMES, people: tuple[int, ...] = PEOPLE, people_frames: int = PEOPLE_FRAMES,
                repeats: int = 1, chunk_frames: int | None = None, workdir: str | None = None) -> dict:
    frames, people = sorted(frames), sorted(people)
    if len(frames) != 3 or len(set(frames)) != 3:
        raise ValueError(f"frames: three different sizes, got {frames}")
    if len(people) < 2 or len(set(people)) != len(people):
        raise ValueError(f"people: two or more different counts, got {people}")
    with tempfile.TemporaryDirectory(dir=workdir, prefix="bench-scale-") as scratch:
        root = Path(scratch)
        options: tuple[str, ...] = ()
        if chunk_frames is not None:
            (root / "config.toml").write_text(f"chunk_frames = {chunk_frames}\n")
            options = ("--config", str(root / "config.toml"))
        runs: dict[tuple[int, int], list[dict]] = {}
        sessions: dict[tuple[int, int], Path] = {}

        def session_of(size: int, persons: int) -> Path:
            if (size, persons) not in sessions:
                sessions[(size, persons)] = write_session(root, size, persons)
            return sessions[(size, persons)]

        def measure(size: int, persons: int) -> dict:
            """The figures of `size` frames of `persons` people, each run once per repeat (a size
            both series hold is run once for both)."""
            if (size, persons) not in runs:
                session = session_of(size, persons)
                runs[(size, persons)] = []
                for repeat in range(repeats):
                    store = root / f"store-{size}f-{persons}p-{repeat}"
                    run = harvest_run(session, store, options)
                    run["person_frames"] = person_frames(store, session.name)
                    runs[(size, persons)].append(run)
            return least(runs[(size, persons)])

        frame_figures = [measure(size, FRAMES_PEOPLE) for size in frames]
        people_figures = [measure(people_frames, persons) for persons in people]

        largest = frames[-1]
        session = session_of(largest, FRAMES_PEOPLE)
        store = root / "store-resume"
        target: list[int] = []

        def at_share() -> bool:
            done, total = done_chunks(store, session.name, "ps")
            if total and not target:
                target.append(math.ceil(RESUME_AT * total))
            return bool(target) and done >= target[0]

        killed = harvest_run(session, store, options, kill_when=at_share)
        done_at_kill, chunks = done_chunks(store, session.name, "ps")
        if "killed_after_s" not in killed:
            raise RuntimeError(f"the resume's run of {largest} frames finished before {RESUME_AT:.0%} of its PS")
        resumed = harvest_run(session, store, options)
        comparison = same_results(root / f"store-{largest}f-{FRAMES_PEOPLE}p-0", store, session.name)
        reference = runs[(largest, FRAMES_PEOPLE)][0]

        result = {
            "frames": {"sizes": frames, "people": FRAMES_PEOPLE, "runs": [runs[(size, FRAMES_PEOPLE)] for size in frames],
                       "figures": frame_figures, "bounds": derive_frames(frames, frame_figures)},
            "people": {"frames": people_frames, "people": people,
                       "runs": [runs[(people_frames, persons)] for persons in people],
                       "figures": people_figures, "bounds": derive_people(people, people_figures)},
            "resume": {"frames": largest, "chunks": chunks, "done_at_kill": done_at_kill, "reference": reference,
                       "killed": killed, "resumed": resumed, **comparison,
                       "bounds": derive_resume(reference, killed, resumed, done_at_kill, chunks,
                                               comparison["identical"])},
            "repeats": repeats, "chunk_frames": chunk_frames, "cameras": CAMERAS,
        }
    result["load_average"] = round(os.getloadavg()[0], 2)
    result["pass"] = all_pass(result)
    return result


def all_pass(result: dict) -> bool:
    """Whether every bound of a result holds."""
    bounds = [result["frames"]["bounds"]["peak_memory"], result["frames"]["bounds"]["store_linear"],
              *result["frames"]["bounds"]["marginal_per_frame"].values(),
              result["people"]["bounds"]["per_person_frame"], *result["resume"]["bounds"].values()]
    return all(bound["pass"] for bound in bounds)


def sizes(text: str) -> tuple[int, ...]:
    """A comma-separated list of positive integers: "100,550,1000"."""
    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of integers: {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"sizes must be positive: {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=sizes, default=FRAMES, help="three session lengths (default 100,550,1000)")
    parser.add_argument("--people", type=sizes, default=PEOPLE, help="people counts (default 2,4,8)")
    parser.add_argument("--people-frames", type=int, default=PEOPLE_FRAMES)
    parser.add_argument("--repeats", type=int, default=1, help="runs of each size; each figure the least")
    parser.add_argument("--chunk-frames", type=int, default=None)
    parser.add_argument("--workdir", default=None)
    args = parser.parse_args(argv)
    print(json.dumps(bench_scale(args.frames, args.people, args.people_frames, args.repeats, args.chunk_frames,
                                 args.workdir)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
