"""Personalisation of a video session, by default the single-person demo (docs/method.md,
Personalisation), every arm unless `--arms` names some.

Round 0 harvest with the generic model; fine-tune it on round 0's annotations of the fine-tune
frames only (alternate blocks of frames; ps-sel's selection ranked over those frames alone);
harvest round 1 with the fine-tuned model; then, on the HELD-OUT frames only, compare round 0 and
round 1, over every person and per person:

* leave-one-camera-out 2D error: each view's heatmap peaks against the projection of the pose
  harvested from the other cameras (image pixels), also per joint;
* limb-length stability: per limb, std / median of its length over the held-out frames (%);
* camera agreement: per pair of cameras, the joint triangulated from their two heatmap peaks,
  reprojected into both (image pixels), also per joint;
* reprojection error: the round's pose projected into every view against that view's peaks;
* target agreement: each model on the same round-0 crops against the same round-0 ps-sel targets
  (heatmap MSE, peak-to-target distance in heatmap pixels).

Those measure agreement with the round's own harvest. With `--cameras cam01,cam02` the rounds
harvest and fine-tune on those cameras only, and are also measured against a reference they did not
produce: the generic model's round-0 harvest from all four cameras (3D error in mm, and 2D error in
the left-out cameras, which no round saw) -- the paper's accuracy check, with the 4-camera harvest
standing in for the ground truth the demo does not have.

    .venv/bin/python bench/bench_personalize.py [--session DIR] [--arms ps-sel,ps,hm-sel,hm] [--epochs 4]
                                                [--loco-stride 1] [--cameras cam01,cam02]

Each arm harvests into its own store (a copy of the round-0 store), so the arms never overwrite each
other; reruns reuse every finished stage and checkpoint. Prints one JSON object on stdout (its
`heldout` holds, per arm, round 0 against round 1 over every person and per person), and progress
and a Markdown table of that comparison on stderr.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from harvest_tasks import stages
from harvest_tasks.heatmaps.registry import load_heatmap_model
from harvest_tasks.products.personalize import (
    ARMS,
    PersonalizeConfig,
    heldout_figures,
    next_round_config,
    personalize_round,
    split_frames,
)
from harvest_tasks.products.personalize.evaluate import reference_figures, target_agreement
from harvest_tasks.session.demo import build_demo_session
from harvest_tasks.session.loading import load_session
from harvest_tasks.store.uris import session_uri
from harvest_tasks.products.rounds import finished_round_group
from storage_schemas.configs import PipelineConfig


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def progress(stage: str, done: int, total: int) -> None:
    if done == total or done % 20 == 0:
        log(f"  {stage}: {done}/{total}")


def harvest_round(session, store: str, config: PipelineConfig, round_index: int) -> float:
    started = time.perf_counter()
    stages.run_all_stages(stages.HarvestContext(session, store, config, round_index, progress=progress))
    return round(time.perf_counter() - started, 1)


def evaluate(session, store: str, round_index: int, frames: np.ndarray, config: PipelineConfig, model, base_group,
             reference=None) -> dict:
    """Held-out figures of a round; `reference` (session, round group): also against that harvest."""
    figures = heldout_figures(session, store, round_index, frames, config, loco=True, progress=progress)
    figures["target_agreement"] = target_agreement(model, session, base_group, frames)
    if reference is not None:
        group = finished_round_group(store, session.session_id, round_index)
        against = reference_figures(session, group, reference[0], reference[1], frames, model)
        figures["reference"] = in_millimetres(against)
    return figures


def in_millimetres(figures: dict) -> dict:
    """reference_3d_{mean,median} in metres (the demo's Qualisys calibration) -> ..._mm."""
    out = {}
    for name, value in figures.items():
        if name.startswith("reference_3d") and name.rsplit("_", 1)[-1] in ("mean", "median"):
            out[f"{name}_mm"] = round(value * 1000, 2)
        else:
            out[name] = value
    return out


def camera_subset_session(session_dir: Path, cameras: list[str]) -> Path:
    """A session dir beside `session_dir` that harvests only `cameras` (session.toml's `cameras`),
    its videos and calibration linked, not copied."""
    target = session_dir.with_name(f"{session_dir.name}-{'-'.join(cameras)}")
    target.mkdir(exist_ok=True)
    for name in ("videos", "calibration"):
        link = target / name
        if not link.exists():
            link.symlink_to((session_dir / name).resolve(), target_is_directory=True)
    text = (session_dir / "session.toml").read_text()
    lines = [f'session_id = "{target.name}"' if line.startswith("session_id") else line for line in text.splitlines()]
    header = lines.index(next(line for line in lines if line.startswith("session_id"))) + 1
    lines.insert(header, "cameras = [" + ", ".join(f'"{c}"' for c in cameras) + "]")
    (target / "session.toml").write_text("\n".join(lines) + "\n")
    return target


KEYS = ("loco_median_px", "loco_mean_px", "loco_within_10px", "reprojection_median_px", "reprojection_mean_px",
        "reprojection_selected_median_px")
REFERENCE_KEYS = ("reference_3d_mean_mm", "reference_3d_median_mm", "reference_3d_within_0.1", "unseen_camera_median_px",
                  "unseen_camera_mean_px")


def deltas(before: dict, after: dict) -> dict:
    out = {k: round(after[k] - before[k], 4) for k in KEYS if k in before and k in after}
    for k in REFERENCE_KEYS:
        if k in before.get("reference", {}) and k in after.get("reference", {}):
            out[k] = round(after["reference"][k] - before["reference"][k], 4)
    for k in ("target_mse", "peak_to_target_median_hm_px"):
        out[k] = round(after["target_agreement"][k] - before["target_agreement"][k], 7)
    return out


COMPARED = ("loco_median_px", "limb_stability_pct_median", "camera_agreement_median_px")
LOCO_TARGET_PCT = -10.0  # issue 21: at least 10 % less held-out leave-one-camera-out error


def change_pct(before: float | None, after: float | None) -> float | None:
    """100 * (after - before) / before; None where either is missing or before is 0."""
    if before is None or after is None or before == 0:
        return None
    return round(100 * (after - before) / before, 2)


def compare_figures(before: dict, after: dict) -> dict:
    """Round 0 against round 1 (held-out figures of one scope: the round's or one person's): each
    of COMPARED before, after and its change in %; and per joint (LOCO, camera agreement) and per
    limb (stability) the change in %."""
    out = {name: {"round0": before.get(name), "round1": after.get(name),
                  "change_pct": change_pct(before.get(name), after.get(name))} for name in COMPARED}
    for name in ("loco_median_px_per_joint", "camera_agreement_median_px_per_joint", "limb_stability_pct"):
        if name in before and name in after:
            out[f"{name}_change_pct"] = {key: change_pct(value, after[name].get(key))
                                         for key, value in before[name].items()}
    return out


def heldout_comparison(round0: dict, round1: dict) -> dict:
    """Round 0 against round 1 over every person (`all`, and whether its LOCO fell by
    LOCO_TARGET_PCT) and per person, matched by track id (a person only one round found is left out)."""
    later = {person["person"]: person for person in round1.get("persons", [])}
    pooled = compare_figures(round0, round1)
    change = pooled["loco_median_px"]["change_pct"]
    return {"all": pooled, "loco_target_met": None if change is None else change <= LOCO_TARGET_PCT,
            "persons": {str(person["person"]): compare_figures(person, later[person["person"]])
                        for person in round0.get("persons", []) if person["person"] in later}}


def markdown_table(arms: dict) -> str:
    """One row per arm and scope (all, person <id>): round 0 -> round 1 (change %) of COMPARED."""
    def cell(figure: dict) -> str:
        if figure["round0"] is None or figure["round1"] is None:
            return "-"
        change = "" if figure["change_pct"] is None else f" ({figure['change_pct']:+.1f} %)"
        return f"{figure['round0']:.2f} -> {figure['round1']:.2f}{change}"

    lines = ["| arm | who | LOCO median px | limb stability median % | camera agreement median px |",
             "|---|---|---|---|---|"]
    for arm, comparison in arms.items():
        scopes = [("all", comparison["all"])] + [(f"person {who}", c) for who, c in comparison["persons"].items()]
        for who, figures in scopes:
            lines.append(f"| {arm} | {who} | " + " | ".join(cell(figures[name]) for name in COMPARED) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/harvest-bench-personalize"))
    parser.add_argument("--session", type=Path, default=None,
                        help="a video session dir; default: the single-person demo, written under --workdir")
    parser.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated, of {','.join(ARMS)} (default: all)")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--learning-rate", type=float, default=None)
    parser.add_argument("--max-train-frames", type=int, default=None)
    parser.add_argument("--loco-stride", type=int, default=1, help="evaluate every n-th held-out frame")
    parser.add_argument("--seed", type=int, default=0, help="fine-tuning seed (batch order, augmentation)")
    parser.add_argument("--cameras", default=None,
                        help="harvest and fine-tune on these cameras only, measured against the all-camera round 0")
    args = parser.parse_args()
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    torch.set_num_threads(max(1, torch.get_num_threads()))
    started = time.perf_counter()

    session_path = args.session.resolve() if args.session else build_demo_session(args.workdir)
    session = load_session(session_path)
    config = PipelineConfig()
    # the demo's stores keep their names (bench_single_view reads store-round0); another session's are its own
    tag = "" if args.session is None else f"-{session.session_id}"
    base_store = str(args.workdir / f"store-round0{tag}")
    log("round 0 harvest (generic model)")
    seconds = {"round0_harvest": harvest_round(session, base_store, config, 0)}
    reference = None
    if args.cameras:
        cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
        reference = (session, finished_round_group(base_store, session.session_id, 0))
        session = load_session(camera_subset_session(session_path, cameras))
        tag += "-" + "-".join(cameras)
        base_store = str(args.workdir / f"store-round0{tag}")
        log(f"round 0 harvest from {cameras} (generic model)")
        seconds["round0_subset_harvest"] = harvest_round(session, base_store, config, 0)
    pconfig = PersonalizeConfig(epochs=args.epochs, learning_rate=args.learning_rate,
                                max_train_frames=args.max_train_frames, seed=args.seed)
    train, held = split_frames(session.frames.stop - session.frames.start, pconfig)
    frames = held[::args.loco_stride]
    base_group = finished_round_group(base_store, session.session_id, 0)
    generic = load_heatmap_model(config.heatmaps.model)
    log(f"round 0 evaluation on {len(frames)} held-out frames")
    t = time.perf_counter()
    round0 = evaluate(session, base_store, 0, frames, config, generic, base_group, reference)
    seconds["round0_evaluation"] = round(time.perf_counter() - t, 1)
    result = {"session": session.session_id, "device": str(generic.device), "seed": args.seed, "cameras": session.camera_names,
              "reference": None if reference is None else f"round 0 of {reference[0].session_id}, cameras {reference[0].camera_names}",
              "fine_tune_frames": len(train), "heldout_frames": len(held), "evaluated_frames": len(frames),
              "split": {"block_frames": pconfig.block_frames, "holdout_every": pconfig.holdout_every},
              "round0": round0, "arms": {}}
    for arm in arms:
        store = str(args.workdir / f"store-{arm}-seed{args.seed}{tag}")
        copy = Path(session_uri(store, session.session_id))
        if not copy.exists():
            shutil.copytree(session_uri(base_store, session.session_id), copy)
        arm_config = pconfig.model_copy(update={"arm": arm})
        log(f"[{arm}] fine-tuning on {len(train)} frames x {len(session.camera_names)} views")
        t = time.perf_counter()
        tuned = personalize_round(session, store, config, 0, arm_config, progress=progress)
        fine_tune_s = round(time.perf_counter() - t, 1)
        log(f"[{arm}] round 1 harvest with {tuned.model_spec}")
        round1_config = next_round_config(config, tuned.model_spec)
        harvest_s = harvest_round(session, store, round1_config, 1)
        log(f"[{arm}] round 1 evaluation")
        t = time.perf_counter()
        model = load_heatmap_model(tuned.model_spec)
        round1 = evaluate(session, store, 1, frames, round1_config, model, base_group, reference)
        result["arms"][arm] = {
            "annotations": tuned.annotations, "reused_checkpoint": tuned.reused, "fine_tune": tuned.figures,
            "round1": round1, "round1_minus_round0": deltas(round0, round1),
            "heldout": heldout_comparison(round0, round1),
            "seconds": {"fine_tune": fine_tune_s, "round1_harvest": harvest_s,
                        "round1_evaluation": round(time.perf_counter() - t, 1)},
        }
    if len(result["arms"]) > 1:
        for figure in ("loco_median_px", "reprojection_median_px"):
            if all(figure in v["round1"] for v in result["arms"].values()):
                result[f"ranking_by_{figure}"] = sorted(result["arms"], key=lambda a: result["arms"][a]["round1"][figure])
        if reference is not None:
            for figure in ("reference_3d_mean_mm", "unseen_camera_median_px"):
                result[f"ranking_by_{figure}"] = sorted(result["arms"], key=lambda a: result["arms"][a]["round1"]["reference"][figure])
    result["seconds"] = {**seconds, "total": round(time.perf_counter() - started, 1)}
    print(markdown_table({arm: v["heldout"] for arm, v in result["arms"].items()}), file=sys.stderr, flush=True)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
