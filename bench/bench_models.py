"""Benchmark: the 2D heatmap models against each other on given sessions (issue 21: which BlazePose).

For each session directory and each model spec, harvest the session into a fresh store of its own
(`python -m flows.cli run SESSION --store STORE --config CONFIG`, the config naming the model in
`heatmaps.model`), evaluate it (`python -m flows.cli evaluate SESSION --store STORE`), and time the
model alone on the session's first frames (`infer_heatmaps`, the model's seconds per crop, as
`bench/bench_heatmaps.py` gives them). Prints ONE JSON row per (session, model) on stdout, as it
goes; progress on stderr.

    python bench/bench_models.py SESSION_DIR [SESSION_DIR ...] --store-root DIR
                                 [--models blazepose-lite,blazepose-full,blazepose-heavy]
                                 [--frames A:B] [--timing-frames 100] [--threads 1] [--reuse] [--no-timing]

`--frames A:B` harvests (and evaluates) only those session frames (`harvest run --frames`), e.g. for
a quick check of the script itself. Stores are `<store-root>/<session_id>-<model>`, the configs
`<store-root>/configs/model-<model>.toml`. Without `--reuse` a store already there is removed first
(a fresh harvest); with it a finished one is kept (the run finds nothing to compute) and only
evaluated. Each row holds the evaluate figures (median reprojection px, leave-one-camera-out px,
limb-length variation %; per person where the session has several), the harvest's wall seconds
(start to exit, its temporary Prefect server included) and the model's ms per crop. The accuracy
figures do not depend on the machine's load; the seconds do: each row carries the 1-minute load
average before its harvest and its timing, so a busy figure can be told from an idle one.

`compare(rows, candidate, baseline)` says, per session, whether one model beats another by the rule
of issue 21: lower reprojection and leave-one-camera-out error, limb-length variation not worse.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

DEFAULT_MODELS = ("blazepose-lite", "blazepose-full", "blazepose-heavy")
FIGURES = ("reprojection_px", "loco_px", "limb_stability_pct")


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


# --- pure parts (tests/bench/test_bench_models.py) -------------------------------------------------------

def config_toml(model: str) -> str:
    """A pipeline config that names the heatmap model and leaves every other field at its default."""
    return f'[heatmaps]\nmodel = "{model}"\n'


def store_name(session_id: str, model: str) -> str:
    """The store folder's name of one (session, model): path-safe (a spec may hold `@`, `/`, `:`)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", f"{session_id}-{model}")


def _round(value, digits: int = 3):
    return None if value is None else round(float(value), digits)


def _mean(values: Mapping[str, float | None]) -> float | None:
    finite = [float(v) for v in values.values() if v is not None]
    return sum(finite) / len(finite) if finite else None


def row_from_evaluation(evaluation: Mapping, model: str) -> dict:
    """One row's figures from an `evaluation.json` (harvest_tasks.products.evaluation.EvaluationResult):
    the round's medians, and each person's where there are several."""
    loco = evaluation.get("loco") or {}
    persons = evaluation.get("persons") or []
    row = {
        "session": evaluation["session_id"],
        "model": model,
        "frames": evaluation.get("num_frames"),
        "cameras": evaluation.get("num_cameras"),
        "selected_pct": _round(None if evaluation.get("selected_fraction") is None
                               else 100 * evaluation["selected_fraction"], 2),
        "reprojection_px": _round(evaluation.get("reprojection_px")),
        "reprojection_px_selected": _round(evaluation.get("reprojection_px_selected")),
        "loco_px": _round(loco.get("median_px")),
        "loco_px_per_camera": {c["camera"]: _round(c.get("median_px")) for c in loco.get("cameras", [])},
        "limb_stability_pct": _round(evaluation.get("limb_stability_pct_median")),
        # The median over limbs hides where the models differ most (the short face limbs): the mean too.
        "limb_stability_pct_mean": _round(_mean(evaluation.get("limb_stability_pct") or {})),
        "limb_stability_pct_per_limb": {k: _round(v, 2)
                                        for k, v in (evaluation.get("limb_stability_pct") or {}).items()},
    }
    if len(persons) > 1:
        row["persons"] = [{
            "person": p["person"],
            "frames_present": p.get("frames_present"),
            "reprojection_px": _round(p.get("reprojection_px")),
            "loco_px": _round(p.get("loco_median_px")),
            "limb_stability_pct": _round(p.get("limb_stability_pct_median")),
        } for p in persons]
    return row


def ms_per_crop(stats: Mapping) -> float | None:
    """The model's milliseconds per crop from `infer_heatmaps`' stats (as bench_heatmaps computes it)."""
    crops = stats.get("crops") or 0
    return round(1000 * stats["model_s"] / crops, 2) if crops else None


def evaluation_path(evaluate_stdout: str) -> Path:
    """The evaluation.json path that `harvest evaluate` prints on its last line ("evaluation: PATH")."""
    for line in reversed(evaluate_stdout.splitlines()):
        if line.startswith("evaluation: "):
            return Path(line.removeprefix("evaluation: ").strip())
    raise ValueError("harvest evaluate printed no 'evaluation: PATH' line")


def compare(rows: Iterable[Mapping], candidate: str, baseline: str, limb_tolerance_pct: float = 0.0) -> dict:
    """Per session: does `candidate` beat `baseline`? Better = strictly lower reprojection and
    leave-one-camera-out error, and limb-length variation no more than the baseline's plus
    `limb_tolerance_pct` (percentage points). Returns {session: {"better": bool, "delta": {figure:
    candidate - baseline}}}; sessions lacking either model, or a figure, are left out / not better."""
    by = {(r["session"], r["model"]): r for r in rows}
    out = {}
    for session in sorted({s for s, _ in by}):
        a, b = by.get((session, candidate)), by.get((session, baseline))
        if a is None or b is None:
            continue
        delta = {f: (None if a.get(f) is None or b.get(f) is None else round(a[f] - b[f], 3)) for f in FIGURES}
        better = (None not in delta.values() and delta["reprojection_px"] < 0 and delta["loco_px"] < 0
                  and delta["limb_stability_pct"] <= limb_tolerance_pct)
        out[session] = {"better": bool(better), "delta": delta}
    return out


# --- the runs ---------------------------------------------------------------------------------------

def _cli(*args: str, env: Mapping[str, str]) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "flows.cli", *args]
    log(" ".join(command))
    done = subprocess.run(command, capture_output=True, text=True, env=dict(env))
    if done.returncode != 0:
        sys.stderr.write(done.stderr[-4000:])
        raise SystemExit(f"bench_models: {' '.join(args[:2])} failed with status {done.returncode}")
    return done


def time_model(session_dir: Path, model_spec: str, frames: int, threads: int | None) -> dict:
    """The model's ms per crop over the session's first `frames` frames (the one-subject tracker's crops)."""
    import torch

    from harvest_tasks.heatmaps.inference import infer_heatmaps
    from harvest_tasks.heatmaps.registry import load_heatmap_model
    from harvest_tasks.heatmaps.video.opening import open_frames
    from harvest_tasks.session.loading import load_session
    from storage_schemas.configs import HeatmapConfig

    if threads:
        torch.set_num_threads(threads)
    session = load_session(session_dir)
    sources = [open_frames(session_dir / session.manifest.videos[c]) for c in session.camera_names]
    span = range(session.frames.start, min(session.frames.stop, session.frames.start + frames))
    model = load_heatmap_model(model_spec, device="cpu")
    stats: dict = {}
    load = os.getloadavg()[0]
    started = time.perf_counter()
    try:
        infer_heatmaps(sources, session.rig, span, model, None, HeatmapConfig(model=model_spec), stats=stats)
    finally:
        for source in sources:
            source.close()
    return {
        "model_ms_per_crop": ms_per_crop(stats),
        "timing_crops": stats.get("crops"),
        "timing_seconds": round(time.perf_counter() - started, 3),
        "timing_torch_threads": torch.get_num_threads(),
        "timing_loadavg_1min": round(load, 2),
    }


def bench_models(sessions: Sequence[Path], store_root: Path, models: Sequence[str] = DEFAULT_MODELS,
                 timing_frames: int = 100, threads: int | None = 1, reuse: bool = False,
                 timing: bool = True, frames: str | None = None) -> list[dict]:
    """Harvest, evaluate and time every (session, model); prints each row as it is done."""
    store_root = Path(store_root).resolve()
    (store_root / "configs").mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if threads:
        env.setdefault("OMP_NUM_THREADS", str(threads))
        env.setdefault("MKL_NUM_THREADS", str(threads))
    env.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    env.setdefault("DO_NOT_TRACK", "1")
    rows = []
    for session_dir in (Path(s).resolve() for s in sessions):
        from harvest_tasks.session.loading import infer_manifest

        session_id = infer_manifest(session_dir).session_id
        for model in models:
            config = store_root / "configs" / f"{store_name('model', model)}.toml"
            config.write_text(config_toml(model))
            store = store_root / store_name(session_id, model)
            if store.exists() and not reuse:
                shutil.rmtree(store)
            load = os.getloadavg()[0]
            started = time.perf_counter()
            _cli("run", str(session_dir), "--store", str(store), "--config", str(config),
                 *(["--frames", frames] if frames else []), env=env)
            harvest_seconds = time.perf_counter() - started
            done = _cli("evaluate", str(session_dir), "--store", str(store), env=env)
            evaluation = json.loads(evaluation_path(done.stdout).read_text())
            row = row_from_evaluation(evaluation, model) | {
                "session_dir": str(session_dir),
                "store": str(store),
                "harvest_seconds": round(harvest_seconds, 1),
                "harvest_loadavg_1min": round(load, 2),
                "cpu_count": os.cpu_count(),
            }
            if timing:
                row |= time_model(session_dir, model, timing_frames, threads)
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sessions", nargs="+", type=Path, help="session directories (e.g. built by `harvest demo`)")
    parser.add_argument("--store-root", type=Path, required=True, help="one store per (session, model) under it")
    parser.add_argument("--models", default=",".join(DEFAULT_MODELS), help="comma-separated heatmap model specs")
    parser.add_argument("--frames", help="A:B, the session frames to harvest (default: all)")
    parser.add_argument("--timing-frames", type=int, default=100, help="frames of each session the model is timed on")
    parser.add_argument("--threads", type=int, default=1, help="torch / OpenMP threads (0: their defaults)")
    parser.add_argument("--reuse", action="store_true", help="keep finished stores (only evaluate and time them)")
    parser.add_argument("--no-timing", action="store_true", help="skip the ms-per-crop timing")
    args = parser.parse_args(argv)
    for session in args.sessions:
        if not session.is_dir():
            parser.error(f"{session} is not a session directory")
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    bench_models(args.sessions, args.store_root, models, args.timing_frames, args.threads or None, args.reuse,
                 not args.no_timing, args.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
