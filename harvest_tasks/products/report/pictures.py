"""Report pictures of a round: reprojection overlays per view, a 3D skeleton plot of a frame and a
per-joint selection/uncertainty plot over time (one per person). Each is rendered to PNG bytes
(`*_png`) and written beside the store by `write_pictures` (local directory or fsspec URI).

One person is drawn with its joints coloured by side; several people each in the colour of their
id (`person_color`) and labelled with it. The identity timeline (`identity_timeline_png`) shows
which person is present in which frame, a row per person."""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from storage_schemas.file_names import safe_file_name
from harvest_tasks.products.report._io import join, write_bytes
from harvest_tasks.products.report.figures import RoundData
from harvest_tasks.products.rounds import as_persons
from harvest_tasks.store.lineage import StoredLineage

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# RGB, by the side of the joint (bones take their child's colour).
LEFT_RGB, RIGHT_RGB, CENTRE_RGB = (255, 140, 0), (40, 140, 255), (60, 220, 90)
PEAK_RGB = (255, 0, 255)
CANVAS_GREY = 64
ABSENT_GREY = 0.9  # the identity timeline's track, where a person is absent (matplotlib grey level)
TIMELINE_NAME = "identity-timeline.png"
# Matplotlib's tab10, indexed by person id (repeating after ten): a person keeps its colour in
# every picture and in the viewer.
PERSON_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                  (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


def joint_side(name: str) -> str:
    return "left" if name.startswith("left") else "right" if name.startswith("right") else "centre"


def joint_colors(joint_names) -> np.ndarray:
    """(J, 3) uint8 RGB colour of each joint (left orange, right blue, centre green)."""
    table = {"left": LEFT_RGB, "right": RIGHT_RGB, "centre": CENTRE_RGB}
    return np.array([table[joint_side(n)] for n in joint_names], dtype=np.uint8)


def person_color(person_id: int) -> tuple[int, int, int]:
    """RGB colour of a person id (PERSON_PALETTE)."""
    return PERSON_PALETTE[int(person_id) % len(PERSON_PALETTE)]


def person_hex(person_id: int) -> str:
    """"#rrggbb" of a person id."""
    return "#{:02x}{:02x}{:02x}".format(*person_color(person_id))


def skeleton_colors(persons: Sequence[RoundData]) -> list[np.ndarray]:
    """(J, 3) uint8 RGB per person: by side for one person, the person's colour for several."""
    if len(persons) == 1:
        return [joint_colors(persons[0].joint_names)]
    return [np.tile(np.array(person_color(p.person_id), np.uint8), (p.num_joints, 1)) for p in persons]


def default_frame(persons: Sequence[RoundData]) -> int:
    """The store frame pictures show: the one nearest the middle among those with the most people."""
    persons = as_persons(persons)
    num_frames = persons[0].num_frames
    counts = np.sum([p.present for p in persons], axis=0)
    candidates = np.flatnonzero(counts == counts.max())
    return int(candidates[np.argmin(np.abs(candidates - num_frames // 2))])


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("could not encode PNG")
    return buffer.tobytes()


def heatmap_background(heatmaps: np.ndarray, roi: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) RGB: the max over joints of one view's heatmaps (J, h, w), warped back from the
    heatmap crop into the image with the ROI (image -> heatmap affine), over a grey canvas."""
    width, height = size
    heat = np.clip(np.max(heatmaps, axis=0), 0, 1).astype(np.float32)
    # WARP_INVERSE_MAP: the matrix maps destination (image) pixels to source (heatmap) pixels.
    warped = cv2.warpAffine(heat, np.asarray(roi, dtype=np.float64), (width, height),
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside = cv2.warpAffine(np.ones_like(heat), np.asarray(roi, dtype=np.float64), (width, height),
                            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    colour = cv2.applyColorMap((warped * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1].astype(np.float32)
    canvas = np.full((height, width, 3), CANVAS_GREY, np.float32)
    alpha = 0.7 * inside[..., None]
    return (canvas * (1 - alpha) + colour * alpha).astype(np.uint8)


def _scale(size: tuple[int, int]) -> int:
    return max(2, round(min(size) / 160))


def _draw_person(image: np.ndarray, data: RoundData, cam, view: int, frame: int, colors: np.ndarray,
                 peak_rgb: tuple[int, int, int], peaks: bool, label: str | None) -> None:
    """Draw one person's projected skeleton, peaks and (if given) label into `image` in place."""
    r = _scale(cam.size)
    colors = [tuple(int(v) for v in rgb) for rgb in colors]
    means = data.mean[frame]
    finite = np.isfinite(means).all(-1)
    pixels, depth = cam.project_with_depth(np.where(finite[:, None], means, 0.0))
    visible = finite & (depth > 0) & np.isfinite(pixels).all(-1)
    shift = 4  # sub-pixel drawing: cv2 takes fixed-point coordinates with `shift` fractional bits
    points = np.round(np.where(visible[:, None], pixels, 0) * (1 << shift)).astype(np.int64)
    points = np.clip(points, -(1 << 28), 1 << 28)

    def at(j: int) -> tuple[int, int]:
        return int(points[j, 0]), int(points[j, 1])

    for p, ch in data.edges:
        if visible[p] and visible[ch]:
            cv2.line(image, at(p), at(ch), colors[ch], max(1, r // 2 + 1), cv2.LINE_AA, shift)
    if peaks and data.peaks is not None:
        for j in range(data.num_joints):
            x, y, _ = data.peaks[frame, view, j]
            if np.isfinite(x) and np.isfinite(y):
                cv2.drawMarker(image, (int(round(x)), int(round(y))), peak_rgb, cv2.MARKER_CROSS, 3 * r, max(1, r // 2))
    for j in range(data.num_joints):
        if not visible[j]:
            continue
        if data.selected[frame, j]:
            cv2.circle(image, at(j), (r + 1) << shift, colors[j], -1, cv2.LINE_AA, shift)
        else:
            cv2.circle(image, at(j), (r + 1) << shift, colors[j], max(1, r // 2), cv2.LINE_AA, shift)
    if label is not None and visible.any():
        top = np.flatnonzero(visible)[np.argmin(pixels[visible, 1])]  # the highest joint in the image
        x, y = int(round(pixels[top, 0])), int(round(pixels[top, 1])) - 3 * r
        cv2.putText(image, label, (x, y), cv2.FONT_HERSHEY_SIMPLEX, r / 6, colors[top], max(1, r // 2), cv2.LINE_AA)


def reprojection_overlay(data: RoundData | Sequence[RoundData], rig, frame: int, camera: int | str,
                         background: np.ndarray | None = None, peaks: bool = True, label: bool = True) -> np.ndarray:
    """(H, W, 3) RGB uint8 of one view at store frame `frame`: each present person's harvested
    skeleton projected into the image (bones from the skeleton tree; selected joints filled,
    unselected hollow) and the person's 2D peaks in the view as small crosses (magenta for one
    person, the person's colour for several, each labelled with its id). Background: the given RGB
    image (e.g. the video frame), else the view's heatmaps warped back into the image, else a grey
    canvas of the camera's size (keypoint sessions have neither video nor heatmaps)."""
    persons = as_persons(data)
    c = rig.index(camera) if isinstance(camera, str) else int(camera)
    cam = rig[c]
    width, height = cam.size
    if background is not None:
        image = np.ascontiguousarray(background[..., :3], dtype=np.uint8).copy()
    else:
        heatmaps = persons[0].heatmaps(frame)
        if heatmaps is not None and persons[0].rois is not None:
            image = heatmap_background(heatmaps[c], persons[0].rois[frame, c], (width, height))
        else:
            image = np.full((height, width, 3), CANVAS_GREY, np.uint8)
    several = len(persons) > 1
    for person, colors in zip(persons, skeleton_colors(persons)):
        if person.present[frame]:
            _draw_person(image, person, cam, c, frame, colors, person_color(person.person_id) if several else PEAK_RGB,
                         peaks, f"id {person.person_id}" if several else None)
    if label:
        r = _scale((width, height))
        text = f"{cam.name}  frame {persons[0].frame_start + frame}"
        cv2.putText(image, text, (2 * r, 5 * r), cv2.FONT_HERSHEY_SIMPLEX, r / 6, (255, 255, 255), max(1, r // 2), cv2.LINE_AA)
    return image


def video_backgrounds(session, frame: int) -> dict[str, np.ndarray]:
    """RGB video frames of store frame `frame` per camera, for sessions recorded as videos or image
    folders; {} for heatmap-only sessions or when a video cannot be read."""
    videos = getattr(session.manifest, "videos", None) or {}
    if session.manifest.heatmaps is not None or not videos:
        return {}
    from harvest_tasks.heatmaps.video.frame_source import VideoError
    from harvest_tasks.heatmaps.video.opening import open_frames

    def read(camera: str) -> np.ndarray | None:
        try:
            with open_frames(session.root / videos[camera]) as source:
                return source.read([session.frames.start + frame])[0]
        except (VideoError, OSError, IndexError, ValueError):
            return None

    # One thread per video: decoding runs in FFmpeg without the GIL, and reaching a frame in the
    # middle of a video with few key frames decodes all the frames before it.
    cameras = [c for c in session.camera_names if c in videos]
    with ThreadPoolExecutor(max_workers=max(1, len(cameras))) as pool:
        images = dict(zip(cameras, pool.map(read, cameras)))
    return {camera: image for camera, image in images.items() if image is not None}


def _new_figure(**options) -> Figure:
    """A Matplotlib figure on the Agg canvas (no pyplot, no GUI backend). Matplotlib is imported
    here, not with the module: a run that finds its report current must not pay its second."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**options)
    FigureCanvasAgg(fig)
    return fig


def _figure_png(fig: Figure, dpi: int = 100) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def skeleton3d_png(data: RoundData | Sequence[RoundData], frame: int, rig=None,
                   groundtruth: np.ndarray | Sequence[np.ndarray | None] | None = None, size_px: int = 600) -> bytes:
    """PNG of the harvested skeletons of store frame `frame` in 3D (Z up, equal axes): bones by side
    (one person) or in each person's colour with its id (several), selected joints filled,
    unselected hollow; the cameras' positions as small markers if `rig` is given; the round-aligned
    ground truth dashed if given ((F, J, 3) of one person, or one array or None per person)."""
    from matplotlib.lines import Line2D

    persons = as_persons(data)
    truths = [groundtruth] if isinstance(groundtruth, np.ndarray) else list(groundtruth or [None] * len(persons))
    several = len(persons) > 1
    fig = _new_figure(figsize=(size_px / 100, size_px / 100))
    ax = fig.add_subplot(projection="3d")
    clouds = []
    handles = []
    for person, colors, truth in zip(persons, skeleton_colors(persons), truths):
        if not person.present[frame]:
            continue
        means = person.mean[frame]
        colors = colors / 255.0
        finite = np.isfinite(means).all(-1)
        clouds.append(means[finite])
        for p, c in person.edges:
            segment = means[[p, c]]
            if np.isfinite(segment).all():
                ax.plot(segment[:, 0], segment[:, 1], segment[:, 2], color=colors[c], linewidth=2.5)
        if truth is not None:
            for p, c in person.edges:
                segment = truth[frame][[p, c]]
                if np.isfinite(segment).all():
                    ax.plot(segment[:, 0], segment[:, 1], segment[:, 2], color="0.4", linewidth=1, linestyle="--")
        chosen = person.selected[frame] & finite
        other = ~person.selected[frame] & finite
        ax.scatter(*means[chosen].T, s=30, c=colors[chosen], depthshade=False)
        ax.scatter(*means[other].T, s=30, facecolors="none", edgecolors=colors[other], depthshade=False)
        if several and finite.any():
            top = means[finite][np.argmax(means[finite, 2])]
            ax.text(*top, f" id {person.person_id}", fontsize=8, color=colors[0])
            handles.append(Line2D([], [], color=colors[0], linewidth=2.5, label=f"person {person.person_id}"))
    handles += [Line2D([], [], marker="o", linestyle="", color="0.2", label="selected"),
                Line2D([], [], marker="o", linestyle="", markerfacecolor="none", color="0.2", label="not selected")]
    if rig is not None:
        centres = np.array([cam.center for cam in rig])
        ax.scatter(*centres.T, marker="^", s=25, c="0.3", depthshade=False)
        handles.append(Line2D([], [], marker="^", linestyle="", color="0.3", label="cameras"))
        for cam, centre in zip(rig, centres):
            ax.text(*centre, f" {cam.name}", fontsize=7, color="0.3")
        clouds.append(centres)
    cloud = np.concatenate(clouds) if any(len(x) for x in clouds) else np.zeros((1, 3))
    lo, hi = cloud.min(0), cloud.max(0)
    centre, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 0.5) * 1.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("X")
    ax.set_ylabel("Y")
    ax.set_zlabel("Z")
    first = persons[0]
    ax.set_title(f"{first.session_id} round {first.round_index} frame {first.frame_start + frame}")
    if any(t is not None for t in truths):
        handles.append(Line2D([], [], linestyle="--", color="0.4", label="ground truth"))
    ax.legend(handles=handles, loc="upper left", fontsize=7)
    return _figure_png(fig)


def uncertainty_png(data: RoundData, width_px: int = 900, title: str = "") -> bytes:
    """PNG of one person's log det(cov) per joint over time (top) and its harvested selection
    (bottom; the selected share over the frames the person is present in). `title` prefixes the
    plots' titles."""
    log_det = data.log_det_cov()
    present = data.present
    share = data.selected[present].mean() if present.any() else float("nan")
    fig = _new_figure(figsize=(width_px / 100, 0.17 * data.num_joints * 2 + 1.6))
    axes = fig.subplots(2, 1, sharex=True)
    extent = (data.frame_start - 0.5, data.frame_start + data.num_frames - 0.5, data.num_joints - 0.5, -0.5)
    image = axes[0].imshow(log_det.T, aspect="auto", interpolation="nearest", cmap="viridis", extent=extent)
    fig.colorbar(image, ax=axes[0], label="log det cov")
    axes[0].set_title(f"{title}uncertainty per joint (smaller is surer)")
    selection = np.where(present[:, None], data.selected, np.nan).T
    absent = "" if present.all() else ", grey: absent"
    if absent:  # frames without the person show the axes' face; not selected is near white
        for ax in axes:
            ax.set_facecolor("0.8")
    image = axes[1].imshow(selection, aspect="auto", interpolation="nearest", cmap="Greens", vmin=0, vmax=1, extent=extent)
    fig.colorbar(image, ax=axes[1], ticks=[0, 1], label="selected")
    axes[1].set_title(f"{title}selected ({100 * share:.0f} % of joints{absent})")
    axes[1].set_xlabel("frame")
    for ax in axes:
        ax.set_yticks(range(data.num_joints), data.joint_names, fontsize=6)
    fig.tight_layout()
    return _figure_png(fig)


@dataclass(frozen=True)
class TimelineLink:
    """Two spans of the identity timeline that may be one identity: the span of column
    `from_person` of the presence array that ends at store frame `from_frame` (its last frame),
    and the span of column `to_person` that starts at store frame `to_frame`."""

    from_person: int
    from_frame: int
    to_person: int
    to_frame: int


def lineage_links(lineage: StoredLineage, person_ids: Sequence[int], frame_start: int = 0) -> list[TimelineLink]:
    """The timeline's links of a stored lineage: each link between two tracklets of one identity
    across missed frames, from the end of the first's span to the start of the second's in that
    identity's row (`person_ids`: the id of each row; session frames made store frames by
    `frame_start`). Links of tracklets back to back join one span and draw nothing."""
    row_of = {int(person_id): row for row, person_id in enumerate(person_ids)}
    links = []
    for link in lineage.links:
        before, after = lineage.tracklets[link.before], lineage.tracklets[link.after]
        row = row_of.get(before.identity)
        if link.gap > 1 and row is not None:
            links.append(TimelineLink(row, before.last_frame - frame_start, row, after.first_frame - frame_start))
    return links


def presence_spans(present: np.ndarray) -> list[tuple[int, int]]:
    """(first, stop) store frames of each run of present frames in a (F,) bool column."""
    padded = np.concatenate([[False], np.asarray(present, bool), [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def identity_timeline_png(present: np.ndarray, person_ids: Sequence[int] | None = None, frame_start: int = 0,
                          links: Sequence[TimelineLink] = (), width_px: int = 900) -> bytes:
    """PNG of who is present when: a row per column of `present` ((F, P) bool, the round's
    presence), labelled with its id from `person_ids` (default: the column), over the session
    frames (`frame_start` + store frame). Each span the person is present in is a bar in the
    person's colour; the frames between spans stay the row's grey track, so gaps show. `links`:
    dashed lines from the end of one span to the start of another."""
    present = np.asarray(present, bool)
    if present.ndim != 2:
        raise ValueError(f"presence must be (frames, persons), not of shape {present.shape}")
    num_frames, num_persons = present.shape
    ids = list(range(num_persons)) if person_ids is None else [int(i) for i in person_ids]
    if len(ids) != num_persons:
        raise ValueError(f"{len(ids)} person ids for a presence of {num_persons} persons")
    fig = _new_figure(figsize=(width_px / 100, 1.1 + 0.3 * num_persons))
    ax = fig.add_subplot()
    left = frame_start - 0.5
    bar = (-0.35, 0.7)  # a row's bar around its centre, leaving a margin between rows
    for row, person_id in enumerate(ids):
        height = (row + bar[0], bar[1])
        # Not antialiased: a span's edge is then its colour or the track's, never a blend.
        ax.broken_barh([(left, num_frames)], height, facecolors=str(ABSENT_GREY), linewidth=0, antialiased=False)
        spans = [(frame_start + first - 0.5, stop - first) for first, stop in presence_spans(present[:, row])]
        ax.broken_barh(spans, height, facecolors=np.array(person_color(person_id)) / 255, linewidth=0, antialiased=False)
    for link in links:
        ax.plot([frame_start + link.from_frame + 0.5, frame_start + link.to_frame - 0.5],
                [link.from_person, link.to_person], color="black", linestyle="--", linewidth=1.2)
    ax.set_xlim(left, left + num_frames)
    ax.set_ylim(num_persons - 0.5, -0.5)  # the first person on top, as in the persons table
    ax.set_yticks(range(num_persons), [f"id {i}" for i in ids])
    ax.set_xlabel("frame")
    ax.set_title("identity timeline: in the person's colour where present, grey where absent")
    fig.tight_layout()
    return _figure_png(fig)


def render_pictures(data: RoundData | Sequence[RoundData], rig, frame: int | None = None,
                    groundtruth: np.ndarray | Sequence[np.ndarray | None] | None = None,
                    backgrounds: Mapping[str, np.ndarray] | Future | None = None,
                    show_cameras: bool = False, lineage: StoredLineage | None = None) -> dict[str, bytes]:
    """{file name: PNG bytes}: one overlay per view and the 3D skeletons of `frame` (default:
    default_frame; cameras drawn if `show_cameras`, which makes the bodies small), the identity
    timeline (TIMELINE_NAME, with the links of `lineage` across an identity's gaps: lineage_links)
    and the uncertainty plot (`uncertainty.png` of one person, `uncertainty-person-<id>.png` of
    each of several). `backgrounds`: RGB images per camera name
    (see `video_backgrounds`), or a Future of them, awaited only once the plots without them are
    drawn; `groundtruth`: as skeleton3d_png."""
    persons = as_persons(data)
    first = persons[0]
    frame = default_frame(persons) if frame is None else int(frame)
    if not 0 <= frame < first.num_frames:
        raise ValueError(f"frame {frame} is outside the round's {first.num_frames} frames")
    tag = f"f{first.frame_start + frame:06d}"
    plots = {f"skeleton3d-{tag}.png": skeleton3d_png(persons, frame, rig if show_cameras else None, groundtruth)}
    present = np.stack([p.present for p in persons], axis=1)
    ids = [p.person_id for p in persons]
    links = lineage_links(lineage, ids, first.frame_start) if lineage is not None else ()
    plots[TIMELINE_NAME] = identity_timeline_png(present, ids, first.frame_start, links)
    if len(persons) == 1:
        plots["uncertainty.png"] = uncertainty_png(first)
    else:
        for person in persons:
            plots[f"uncertainty-person-{person.person_id}.png"] = uncertainty_png(person, title=f"person {person.person_id}: ")
    backgrounds = (backgrounds.result() if isinstance(backgrounds, Future) else backgrounds) or {}
    overlays = {}
    for cam in rig:
        image = reprojection_overlay(persons, rig, frame, cam.name, backgrounds.get(cam.name))
        overlays[f"overlay-{safe_file_name('camera', cam.name)}-{tag}.png"] = encode_png(image)
    return {**overlays, **plots}


def write_pictures(pictures: Mapping[str, bytes], out_dir: str | os.PathLike) -> dict[str, str]:
    """Write rendered pictures under a local directory or URI prefix; {file name: path or URI}."""
    return {name: write_bytes(png, join(out_dir, name)) for name, png in pictures.items()}
