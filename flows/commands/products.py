"""`harvest export` and `harvest evaluate`: what is made from a finished round, and the check of
an --out before the work that writes it."""

from __future__ import annotations

import argparse
from pathlib import Path

from storage_schemas.errors import HarvestError


def load_session_id(path: Path) -> str:
    from harvest_tasks.session.loading import infer_manifest

    return infer_manifest(Path(path)).session_id


def cmd_export(args: argparse.Namespace) -> int:
    from harvest_tasks.products.exports import export_round
    from harvest_tasks.session.loading import load_session

    bvh_options = {"up": getattr(args, "bvh_up", None), "units": getattr(args, "bvh_units", None)}
    for name, value in bvh_options.items():
        if value is not None and args.format != "bvh":
            raise HarvestError(f"--bvh-{name} is for --format bvh, not {args.format}")
    # coco and training-set need the rig (and videos), trc and bvh the fps: the loaded session; npz the id.
    session = args.session
    if Path(args.session).is_dir():
        session = load_session_id(args.session) if args.format == "npz" else load_session(args.session)
    options = {"images": "crops"} if args.format == "coco" and getattr(args, "crops", False) else {}
    if args.format == "bvh":
        options = {name: value for name, value in bvh_options.items() if value is not None}
    out = export_round(args.format, args.store, session, args.out, args.round, **options)
    for path in out if isinstance(out, list) else [out]:
        print(f"wrote {path}")
    return 0


def check_out(out: str | Path | None, folder: bool) -> None:
    """Refuse a local --out of the wrong kind (a file for a folder, a folder for a file) before
    the work that ends in writing it: minutes of evaluation or training."""
    from harvest_tasks.store.uris import local_path

    path = local_path(out) if out is not None else None
    if path is None:
        return
    if folder and path.exists() and not path.is_dir():
        raise HarvestError(f"--out {path} is a file, expected a folder (or a new path)")
    if not folder and path.is_dir():
        raise HarvestError(f"--out {path} is a directory, expected the file to write")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from flows.display import stage_progress
    from harvest_tasks.products.evaluation import evaluate_round
    from harvest_tasks.session.loading import load_session

    if not Path(args.session).is_dir():
        raise HarvestError(f"harvest evaluate needs the session directory (for its calibration), got {args.session}")
    check_out(args.out, folder=True)
    session = load_session(args.session)
    if args.reference_session is not None and args.reference_store is None:
        raise HarvestError("--reference-session names the reference's session; give its store with --reference-store")
    with stage_progress() as progress:
        result = evaluate_round(args.store, session, args.round, out=args.out, progress=progress,
                                reference_store=args.reference_store, reference_session=args.reference_session,
                                reference_round=args.reference_round)
    print("\n".join(result.summary_lines()))
    print(f"evaluation: {result.files['evaluation.json']}")
    return 0
