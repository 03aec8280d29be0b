"""Digests of every stored array of a round, to check that a change of the code moves no array.

Harvests a fixed set of sessions, one per kind of evidence (the single-person demo, the first
frames of the multi-person demo, a synthetic keypoint session, a synthetic full-frame heatmap
session and the same heatmaps followed as one subject), through every stage in this process, then
prints, per session, the sha256 of each array's decoded values (dtype and shape included)::

    python -m bench.store_digests --scratch /tmp/digests-new > new.json
    PYTHONPATH=/path/to/old/checkout python -m bench.store_digests --scratch /tmp/digests-old > old.json
    python -m bench.store_digests --compare old.json new.json

The comparison names each array that differs, or that only one side has, and exits 1 if any does.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

# One session per kind of evidence (and the full-frame heatmaps once more, followed as one subject).
SESSION_NAMES = ("demo-single-person", "demo-multi-person", "keypoints", "full-frame", "full-frame-subject")
MULTI_PERSON_DEMO_FRAMES = 30  # two tile searches (frames 0 and 25) and a tracker's worth of frames


def _build(name: str, folder: Path) -> tuple[Path, tuple[int, int] | None]:
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.synthetic.multiperson import make_multiperson_session

    if name == "demo-single-person":
        return build_demo_session(folder, "Demo_SinglePerson"), None
    if name == "demo-multi-person":
        return build_demo_session(folder, "Demo_MultiPerson"), (0, MULTI_PERSON_DEMO_FRAMES)
    form = "keypoints" if name == "keypoints" else "heatmaps"
    session = make_multiperson_session(folder / name, num_frames=16, num_people=3, form=form, seed=0)
    if name == "full-frame-subject":
        toml = session.path / "session.toml"
        toml.write_text(toml.read_text() + "persons = 1\n")
    return session.path, None


def array_digests(group) -> dict[str, str]:
    """sha256 of each array of a zarr group: dtype, shape and the decoded bytes."""
    digests = {}
    for name, array in sorted(group.arrays()):
        values = np.ascontiguousarray(array[...])
        digest = hashlib.sha256(f"{values.dtype.str}|{values.shape}|".encode())
        digest.update(values.tobytes())
        digests[name] = digest.hexdigest()
    return digests


def harvest_digests(names: list[str], scratch: Path, grid_size: int) -> dict[str, dict[str, str]]:
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.stages import HarvestContext, run_all_stages
    from storage_schemas.configs import FusionConfig, PipelineConfig
    from storage_schemas.manifest import FrameRange

    out = {}
    for name in names:
        path, frames = _build(name, scratch / "sessions")
        session = load_session(path, FrameRange(start=frames[0], stop=frames[1]) if frames else None)
        config = PipelineConfig(fusion=FusionConfig(grid_size=grid_size))
        ctx = HarvestContext(session, str(scratch / "stores" / name), config)
        run_all_stages(ctx)
        out[name] = array_digests(ctx.round)
        print(f"{name}: {len(out[name])} arrays", file=sys.stderr)
    return out


def compare(old: dict[str, dict[str, str]], new: dict[str, dict[str, str]]) -> list[str]:
    """One line per array that differs or that only one side has."""
    lines = []
    for session in sorted(set(old) | set(new)):
        a, b = old.get(session, {}), new.get(session, {})
        for name in sorted(set(a) | set(b)):
            if a.get(name) != b.get(name):
                what = "only old" if name not in b else "only new" if name not in a else "differs"
                lines.append(f"{session}/{name}: {what}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scratch", type=Path, help="folder for the sessions and stores")
    parser.add_argument("--sessions", nargs="*", default=list(SESSION_NAMES), choices=SESSION_NAMES)
    parser.add_argument("--grid-size", type=int, default=32, help="PS grid (64 is the default of a run)")
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("OLD", "NEW"))
    args = parser.parse_args(argv)
    if args.compare:
        lines = compare(*(json.loads(p.read_text()) for p in args.compare))
        print("\n".join(lines) if lines else "every array identical")
        return 1 if lines else 0
    if args.scratch is None:
        parser.error("--scratch is needed to harvest")
    print(json.dumps(harvest_digests(args.sessions, args.scratch, args.grid_size), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
