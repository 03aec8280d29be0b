"""bench_scale: its JSON's structure, and each bound derived from the raw figures: with a stand-in
for `harvest run` whose figures are known (fast), and once through the real command at tiny sizes
(slow)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from bench import bench_scale

STAGES = ("evidence", "persons", "cubes", "limbs", "ps", "selection")


def fake_figures(frames: int, people: int, repeat: int) -> dict:
    """Known figures of a run: costs that grow with the frames and people, the repeats apart."""
    work = frames * people
    return {"wall_s": 10.0 + 0.05 * work + 0.01 * work**1.5 + repeat,
            "stage_s": {stage: (i + 1) * 0.01 * work + 0.5 * repeat for i, stage in enumerate(STAGES)},
            "chunks_computed": {stage: 1 for stage in STAGES},
            "peak_tree_rss_bytes": 10**9 + 10**5 * work - repeat, "peak_rss_bytes": 5 * 10**8 + 10**4 * work,
            "store_bytes": 2 * 10**6 + 3 * 10**4 * frames * people, "zarr_bytes": 10**4 * work}


@pytest.fixture
def stand_in(monkeypatch, tmp_path):
    """bench_scale with `harvest run`, the sessions and the stores stood in for: each run's figures
    from fake_figures; the resume's run killed with 4 of 6 PS chunks done."""
    calls: list[tuple[str, str, bool]] = []
    repeats: dict[str, int] = {}

    def run(session, store, options=(), kill_when=None):
        calls.append((session.name, store.name, kill_when is not None))
        frames, people = (int(part[:-1]) for part in session.name.split("-")[1:])
        if kill_when is not None:
            assert kill_when()
            return {**fake_figures(frames, people, 0), "killed_after_s": 3.0, "left_running": []}
        if store.name == "store-resume":
            return {**fake_figures(frames, people, 0), "wall_s": 7.5, "chunks_computed": {"ps": 2}}
        repeat = repeats.setdefault(session.name, 0)
        repeats[session.name] += 1
        return fake_figures(frames, people, repeat)

    def write_session(root, frames, people):
        path = root / f"keypoints-{frames}f-{people}p"
        path.mkdir(exist_ok=True)
        return path

    monkeypatch.setattr(bench_scale, "harvest_run", run)
    monkeypatch.setattr(bench_scale, "write_session", write_session)
    monkeypatch.setattr(bench_scale, "person_frames",
                        lambda store, session_id: math.prod(int(part[:-1]) for part in session_id.split("-")[1:]))
    monkeypatch.setattr(bench_scale, "done_chunks", lambda store, session_id, stage: (4, 6))
    monkeypatch.setattr(bench_scale, "same_results", lambda first, second, session_id: {
        "identical": True, "means_identical": True, "persons_identical": True, "arrays_differing": []})
    return calls


def test_every_run_and_bound_is_reported(stand_in, tmp_path):
    result = bench_scale.bench_scale(frames=(16, 8, 24), people=(3, 2), people_frames=8, workdir=str(tmp_path))
    json.dumps(result, allow_nan=False)  # strict JSON
    assert result["frames"]["sizes"] == [8, 16, 24] and result["people"]["people"] == [2, 3]
    assert set(result["frames"]["bounds"]["marginal_per_frame"]) == {"run", *STAGES}
    for run in [*result["frames"]["figures"], *result["people"]["figures"]]:
        assert set(run) >= {"wall_s", "stage_s", "peak_tree_rss_bytes", "store_bytes"}
    assert set(result["resume"]["bounds"]) == {"identical", "resume_cost", "nothing_left_running", "done_chunks_kept"}
    # 8 frames of 2 people is in both series and is run once; the resume reuses the 24-frame run.
    sessions = [name for name, store, killed in stand_in if store != "store-resume"]
    assert sorted(sessions) == ["keypoints-16f-2p", "keypoints-24f-2p", "keypoints-8f-2p", "keypoints-8f-3p"]
    assert [killed for _, store, killed in stand_in if store == "store-resume"] == [True, False]
    assert list(tmp_path.iterdir()) == []  # the scratch folder is removed


def test_the_bounds_follow_from_the_raw_figures(stand_in, tmp_path):
    result = bench_scale.bench_scale(frames=(8, 16, 24), people=(2, 3), people_frames=8, workdir=str(tmp_path))
    frames, figures = result["frames"]["sizes"], result["frames"]["figures"]
    bounds = result["frames"]["bounds"]
    for key, values in [("run", [run["wall_s"] for run in figures]),
                        *[(stage, [run["stage_s"][stage] for run in figures]) for stage in STAGES]]:
        first, second = (values[1] - values[0]) / 8, (values[2] - values[1]) / 8
        assert bounds["marginal_per_frame"][key]["value"] == round(second / first, 4), key
        assert bounds["marginal_per_frame"][key]["pass"] == (second / first <= 1.05), key
    # The run's wall time grows faster than the frames (its work**1.5 term), the stages' do not.
    assert not bounds["marginal_per_frame"]["run"]["pass"]
    assert all(bounds["marginal_per_frame"][stage]["pass"] for stage in STAGES)
    memory = figures[2]["peak_tree_rss_bytes"] / figures[0]["peak_tree_rss_bytes"]
    assert bounds["peak_memory"]["value"] == round(memory, 4) and bounds["peak_memory"]["pass"] == (memory <= 1.2)
    assert bounds["store_linear"]["value"] == 1.0 and bounds["store_linear"]["pass"]

    people = result["people"]["figures"]
    ratio = (people[1]["wall_s"] / people[1]["person_frames"]) / (people[0]["wall_s"] / people[0]["person_frames"])
    assert [run["person_frames"] for run in people] == [16, 24]  # the stand-in's present flags
    assert result["people"]["bounds"]["per_person_frame"]["value"] == round(ratio, 4)

    resume = result["resume"]
    allowed = (1 - 4 / 6) * resume["reference"]["wall_s"] + 5.0
    assert resume["bounds"]["resume_cost"]["bound"] == round(allowed, 2)
    assert resume["bounds"]["resume_cost"]["pass"] == (7.5 <= allowed)
    assert resume["bounds"]["done_chunks_kept"] == {"value": 2, "bound": 2, "pass": True}
    assert resume["bounds"]["nothing_left_running"]["pass"] and resume["bounds"]["identical"]["pass"]
    assert result["pass"] == bench_scale.all_pass(result)


def test_each_figure_is_the_least_of_its_repeats(stand_in, tmp_path):
    result = bench_scale.bench_scale(frames=(8, 16, 24), people=(2, 3), people_frames=8, repeats=2,
                                     workdir=str(tmp_path))
    for runs, figures in zip(result["frames"]["runs"], result["frames"]["figures"]):
        assert len(runs) == 2
        assert figures["wall_s"] == min(run["wall_s"] for run in runs)
        assert figures["peak_tree_rss_bytes"] == min(run["peak_tree_rss_bytes"] for run in runs)
        assert figures["stage_s"] == {stage: min(run["stage_s"][stage] for run in runs) for stage in STAGES}


def test_a_first_interval_that_cost_nothing_has_no_ratio():
    assert bench_scale.growth([1, 2, 3], [5.0, 5.0, 5.0], 1.05)["pass"]
    flat_then_up = bench_scale.growth([1, 2, 3], [5.0, 4.0, 6.0], 1.05)
    assert flat_then_up["value"] is None and not flat_then_up["pass"]
    steady = bench_scale.growth([100, 550, 1000], [1.0, 10.0, 19.0], 1.05)
    assert steady["value"] == 1.0 and steady["pass"] and math.isclose(steady["excess"], -0.45)


def test_a_store_that_grows_slower_than_the_frames_is_not_linear():
    figures = [fake_figures(frames, 2, 0) for frames in (100, 550, 1000)]
    figures[2]["store_bytes"] = figures[1]["store_bytes"] + (figures[1]["store_bytes"] - figures[0]["store_bytes"]) // 2
    assert not bench_scale.derive_frames([100, 550, 1000], figures)["store_linear"]["pass"]


def test_descendants_follow_the_whole_tree():
    processes = {10: (1, 10, 100), 11: (10, 10, 101), 12: (11, 12, 102), 13: (1, 13, 103), 14: (12, 12, 104)}
    assert bench_scale.descendants(10, processes) == {11: 101, 12: 102, 14: 104}


def test_the_scale_options_are_the_scale_benchmarks_alone():
    from flows.cli_parser import build_parser
    from flows.commands.operations import cmd_bench
    from storage_schemas.errors import HarvestError

    args = build_parser().parse_args(["bench", "shelf", "--frames", "1,2,3", "--concurrency", "1"])
    assert args.frames == (1, 2, 3)
    with pytest.raises(HarvestError, match="--frames: for the scale benchmark, not shelf"):
        cmd_bench(args)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "scale", "--people", "2,x"])


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc"), reason="follows the run's processes in /proc")
def test_the_benchmark_at_tiny_sizes(tmp_path):
    """`harvest bench scale` itself: every run through `harvest run`, the resume killed and resumed."""
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1"}
    done = subprocess.run([sys.executable, "-m", "flows.cli", "bench", "scale", "--frames", "8,16,24", "--people",
                           "2,3", "--people-frames", "8", "--chunk-frames", "4", "--json"],
                          capture_output=True, text=True, env={**env, "TMPDIR": str(tmp_path)}, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    figures = result["frames"]["figures"]
    assert [sorted(run["stage_s"]) for run in figures] == [sorted(STAGES)] * 3
    assert all(run["peak_tree_rss_bytes"] >= run["peak_rss_bytes"] > 0 for run in figures)
    assert figures[0]["store_bytes"] < figures[1]["store_bytes"] < figures[2]["store_bytes"]
    assert [run["person_frames"] for run in result["people"]["figures"]] == [16, 24]
    resume = result["resume"]
    assert resume["chunks"] == 6 and resume["done_at_kill"] >= 4
    assert resume["killed"]["left_running"] == [] and resume["identical"], resume
    assert resume["arrays_differing"] == []
    assert resume["bounds"]["done_chunks_kept"]["pass"]
    derived = bench_scale.derive_frames(result["frames"]["sizes"], figures)
    assert derived == json.loads(json.dumps(result["frames"]["bounds"]))
    assert list(tmp_path.glob("bench-scale-*")) == []  # every store and session removed
    assert np.isfinite(result["load_average"])
