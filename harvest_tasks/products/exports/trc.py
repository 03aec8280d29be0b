"""OpenSim / Pose2Sim TRC marker files of a finished round, one per person.

    export_trc(store_uri, "walk", "walk.trc", fps=30)          # one subject; or session=..., for its fps
    export_trc_persons(store_uri, "room", "room.trc", fps=30)  # [room_P0.trc, room_P1.trc, ...]

One file per person, as Pose2Sim writes a multi-person trial: a round of one subject is `out`
itself; with several people person <id> (its id in the round's persons table) is
`<stem>_P<id><suffix>` beside `out` (Pose2Sim names its files `<trial>_P<n>_<first>-<last>.trc`;
the frame range is in the header here). Every file spans the round's frames; the rows of the
frames a person is absent in have every field empty, like an unselected joint.

Layout (tab separated, as Pose2Sim's `make_trc` writes it)::

    PathFileType  4  (X/Y/Z)  walk.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    30        30          8          17          m      30            0                   8
    Frame#  Time  nose        left_eye    ...
                  X1  Y1  Z1  X2  Y2  Z2  ...
    0       0     x   y   z   x   y   z   ...

* Frame# is the session frame index, Time = Frame# / DataRate (seconds).
* Axes (`axes="pose2sim"`, the default): OpenSim is Y-up, our world (Pose2Sim/Anipose and
  Qualisys calibrations) is Z-up. Like Pose2Sim's `zup2yup`, TRC (X, Y, Z) = world (y, z, x): a
  cyclic permutation, so a right-handed proper rotation, and the TRC of a Harvest round lines up
  with a Pose2Sim TRC of the same calibrated session. A point at world z = 1 has TRC Y = 1.
  `axes="world"` writes world (x, y, z) unchanged.
* Units: the calibration's world units, written as `units` ("m" for Pose2Sim/Qualisys rigs).
* Joints that were not harvested as annotations (`selected` false) and NaN means are written as
  empty fields, as Pose2Sim does (pandas writes NaN as an empty field; OpenSim reads an empty field
  as a missing marker). `unselected="nan"` writes the text NaN instead, `unselected="keep"` writes
  every joint's mean.
* Marker names: the skeleton's joint names, or `marker_names="pose2sim"` for Pose2Sim's spelling
  (left_shoulder -> LShoulder, nose -> Nose).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harvest_tasks.products.exports._common import ExportError, atomic_file, local_target
from harvest_tasks.products.rounds import RoundData, read_finished_persons

AXES = ("pose2sim", "world")
# TRC (X, Y, Z) = world[PERMUTATION]
POSE2SIM_PERMUTATION = (1, 2, 0)


def _axis_order(axes: str, inverse: bool) -> list[int]:
    """The world -> TRC axis order of `axes` (TRC -> world when `inverse`)."""
    if axes not in AXES:
        raise ExportError(f"TRC axes must be one of {AXES}, got {axes!r}")
    order = (0, 1, 2) if axes == "world" else POSE2SIM_PERMUTATION
    return list(np.argsort(order)) if inverse else list(order)


def world_to_trc(points: np.ndarray, axes: str = "pose2sim") -> np.ndarray:
    """(..., 3) world (Z up) -> TRC axes."""
    return np.asarray(points)[..., _axis_order(axes, inverse=False)]


def trc_to_world(points: np.ndarray, axes: str = "pose2sim") -> np.ndarray:
    """(..., 3) TRC axes -> world (the inverse of `world_to_trc`)."""
    return np.asarray(points)[..., _axis_order(axes, inverse=True)]


def pose2sim_marker_name(joint: str) -> str:
    """left_shoulder -> LShoulder, right_big_toe -> RBigToe, nose -> Nose."""
    parts = joint.split("_")
    prefix = ""
    if parts[0] in ("left", "right") and len(parts) > 1:
        prefix, parts = parts[0][0].upper(), parts[1:]
    return prefix + "".join(p[:1].upper() + p[1:] for p in parts)


def _number(value: float) -> str:
    return f"{value:.6f}"


def trc_text(points: np.ndarray, marker_names: list[str], fps: float, frame_start: int = 0, units: str = "m",
             file_name: str = "harvest.trc", unselected_text: str = "") -> str:
    """TRC text of (F, M, 3) points already in TRC axes; NaN coordinates become `unselected_text`."""
    num_frames, num_markers = points.shape[:2]
    rate = f"{fps:g}"
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{file_name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        "\t".join([rate, rate, str(num_frames), str(num_markers), units, rate, str(frame_start), str(num_frames)]),
        "Frame#\tTime\t" + "\t\t\t".join(marker_names) + "\t\t\t",
        "\t\t" + "\t".join(f"X{m + 1}\tY{m + 1}\tZ{m + 1}" for m in range(num_markers)) + "\t",
    ]
    for f in range(num_frames):
        frame = frame_start + f
        values = [unselected_text if not np.isfinite(v) else _number(float(v)) for v in points[f].reshape(-1)]
        lines.append("\t".join([str(frame), f"{frame / fps:.6f}", *values]))
    return "\n".join(lines) + "\n"


def trc_person_path(out: Path, person_id: int) -> Path:
    """Person `person_id`'s file of a round with several people: `<stem>_P<id><suffix>` beside `out`."""
    return out.with_name(f"{out.stem}_P{person_id}{out.suffix}")


def person_trc_text(data: RoundData, fps: float, file_name: str, axes: str = "pose2sim", units: str = "m",
                    unselected: str = "empty", marker_names: str = "harvest") -> str:
    """TRC text of one person's means: frames it is absent in and (unless `unselected="keep"`)
    joints not selected are written as `unselected` ("empty" fields or the text "NaN")."""
    points = data.mean.copy()
    points[~data.present] = np.nan
    if unselected != "keep":
        points[~data.selected] = np.nan
    names = list(data.joint_names)
    if marker_names == "pose2sim":
        names = [pose2sim_marker_name(n) for n in names]
    return trc_text(world_to_trc(points, axes), names, fps, data.frame_start, units, file_name,
                    "NaN" if unselected == "nan" else "")


def _trc_files(store_uri, session_id: str, out, round_index: int, fps: float | None, session, axes: str,
               units: str, unselected: str, marker_names: str) -> list[tuple[Path, str]]:
    """(path, text) of every person's TRC file, checked and made before anything is written."""
    if unselected not in ("empty", "nan", "keep"):
        raise ExportError(f"TRC unselected must be 'empty', 'nan' or 'keep', got {unselected!r}")
    if marker_names not in ("harvest", "pose2sim"):
        raise ExportError(f"TRC marker_names must be 'harvest' or 'pose2sim', got {marker_names!r}")
    world_to_trc(np.zeros(3), axes)  # validates axes
    out = local_target(out, "TRC")
    persons = read_finished_persons(str(store_uri), session_id, round_index)
    if fps is None and session is not None:
        fps = session.manifest.fps
    if fps is None or not fps > 0:
        raise ExportError(f"session {session_id} has no frame rate: set fps in its session.toml (TRC needs DataRate)")
    paths = [out] if len(persons) == 1 else [trc_person_path(out, data.person_id) for data in persons]
    return [(path, person_trc_text(data, float(fps), path.name, axes, units, unselected, marker_names))
            for path, data in zip(paths, persons)]


def _write(files: list[tuple[Path, str]]) -> list[Path]:
    for path, text in files:
        with atomic_file(path) as temporary:
            temporary.write_text(text)
    return [path for path, _ in files]


def export_trc_persons(store_uri: str | os.PathLike, session_id: str, out: str | os.PathLike, round_index: int = 0,
                       fps: float | None = None, session=None, axes: str = "pose2sim", units: str = "m",
                       unselected: str = "empty", marker_names: str = "harvest") -> list[Path]:
    """Write every person's TRC file (see the module doc: `out` for one subject, `<stem>_P<id>`
    otherwise) and return their paths in the order of the persons table; fps from `fps` or the
    session's manifest. Refuses an unfinished round before anything is written."""
    return _write(_trc_files(store_uri, session_id, out, round_index, fps, session, axes, units, unselected,
                             marker_names))


def export_trc(store_uri: str | os.PathLike, session_id: str, out: str | os.PathLike, round_index: int = 0,
               fps: float | None = None, session=None, axes: str = "pose2sim", units: str = "m",
               unselected: str = "empty", marker_names: str = "harvest") -> Path:
    """Write a one-subject round's means as the TRC file `out` (see the module doc); fps from `fps`
    or the session's manifest. Refuses an unfinished round, and a round of several people
    (export_trc_persons writes those), before anything is written."""
    files = _trc_files(store_uri, session_id, out, round_index, fps, session, axes, units, unselected, marker_names)
    if len(files) > 1:
        raise ExportError(f"session {session_id} round {round_index} has {len(files)} people: "
                          "export_trc_persons writes one TRC per person")
    return _write(files)[0]


@dataclass
class TrcData:
    marker_names: list[str]
    frames: np.ndarray  # (F,) int
    times: np.ndarray  # (F,) seconds
    points: np.ndarray  # (F, M, 3) in the file's axes, NaN for empty fields
    data_rate: float
    units: str
    orig_data_start_frame: int


def read_trc(path: str | os.PathLike) -> TrcData:
    """Parse a TRC file (Pose2Sim's layout, or OpenSim's with a blank line after the X1 Y1 Z1 row)."""
    lines = Path(path).read_text().splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise ValueError(f"{path}: not a TRC file (no PathFileType header)")
    keys = lines[1].split("\t")
    values = lines[2].split("\t")
    header = dict(zip(keys, values))
    names = [n for n in lines[3].split("\t")[2:] if n.strip()]
    num_markers = len(names)
    frames, times, rows = [], [], []
    for line in lines[5:]:
        if not line.strip():
            continue
        fields = line.split("\t")
        coords = fields[2:2 + 3 * num_markers]
        coords += [""] * (3 * num_markers - len(coords))
        frames.append(int(float(fields[0])))
        times.append(float(fields[1]))
        rows.append([float(v) if v.strip() else np.nan for v in coords])
    points = np.array(rows, dtype=np.float64).reshape(len(rows), num_markers, 3)
    return TrcData(marker_names=names, frames=np.array(frames, dtype=int), times=np.array(times), points=points,
                   data_rate=float(header["DataRate"]), units=header["Units"],
                   orig_data_start_frame=int(float(header["OrigDataStartFrame"])))
