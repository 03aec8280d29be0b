"""A self-contained HTML report of a round: summary tables (per person when there are several),
the pictures as base64 PNG and an interactive 3D viewer (plain JavaScript on a <canvas>, data
embedded as JSON; several people each in the colour of their id). Nothing is fetched from the
network: no external scripts, styles, fonts or images. The summary, the persons, the identity
timeline, the pictures of a frame and the 3D view come first; the plots over time follow, then the
per-joint and per-limb tables, folded (<details>)."""

from __future__ import annotations

import base64
import html
import json
import math
import os
from collections.abc import Mapping, Sequence

import numpy as np

from harvest_tasks.products.report._io import write_bytes
from harvest_tasks.products.report.figures import SHORT_TRACK_FRAMES, IdentityHealth, JointFigures, RoundData, RoundFigures
from harvest_tasks.products.report.pictures import TIMELINE_NAME, joint_side, person_hex
from harvest_tasks.products.rounds import as_persons

DATA_ELEMENT_ID = "harvest-data"

_STYLE = """
body{font:14px/1.4 system-ui,sans-serif;margin:24px;color:#222;max-width:1200px}
h1{font-size:22px}h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:8px 0}td,th{padding:2px 10px;border-bottom:1px solid #eee;text-align:right}
th:first-child,td:first-child{text-align:left}
#viewer{background:#1b1d23;border-radius:4px;cursor:grab;touch-action:none;display:block}
.controls{margin:6px 0}.controls input[type=range]{width:420px;vertical-align:middle}
.pics img{max-width:100%;margin:4px 0;border:1px solid #ddd}figure{margin:4px 0}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(280px,1fr));gap:8px}
.note{color:#666}details{margin:4px 0}summary{cursor:pointer;color:#345}
"""

# The viewer: orbit (drag), zoom (wheel), frame slider with play/pause. World Z is up.
_VIEWER_JS = r"""
(function () {
  const D = JSON.parse(document.getElementById("harvest-data").textContent);
  const canvas = document.getElementById("viewer"), g = canvas.getContext("2d");
  const slider = document.getElementById("frame"), label = document.getElementById("frame-label");
  const play = document.getElementById("play"), showCams = document.getElementById("cameras");
  const COLOURS = {l: "#ff8c00", r: "#288cff", c: "#3cdc5a"};
  // Per frame, one skeleton per present person; one person's rounds carry joints/selected only.
  const SKELETONS = D.skeletons || D.joints.map((pose, f) => [{person: 0, joints: pose, selected: D.selected[f]}]);
  const PERSONS = D.persons || [{id: 0, colour: null}];
  const F = SKELETONS.length, J = D.joint_names.length;
  let yaw = -0.7, pitch = 0.35, zoom = 1.0, frame = 0, timer = null;

  // Frame the view on every harvested joint of the session (and the cameras when shown).
  function bounds(withCameras) {
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    const add = p => { if (p) for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], p[k]); hi[k] = Math.max(hi[k], p[k]); } };
    SKELETONS.forEach(f => f.forEach(s => s.joints.forEach(add)));
    if (withCameras) D.cameras.forEach(c => add(c.center));
    if (!isFinite(lo[0])) return {centre: [0, 0, 0], radius: 1, floor: 0};
    const centre = lo.map((v, k) => (v + hi[k]) / 2);
    const radius = Math.max(0.5, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2);
    return {centre: centre, radius: radius, floor: lo[2]};
  }
  let box = bounds(false);
  const floor = bounds(false).floor;

  function project(p) {
    const x = p[0] - box.centre[0], y = p[1] - box.centre[1], z = p[2] - box.centre[2];
    const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    const xr = cy * x - sy * y, yr = sy * x + cy * y;          // turn about Z
    const up = yr * sp + z * cp, depth = yr * cp - z * sp;    // tilt: the eye looks down by `pitch`
    const eye = 3 * box.radius / zoom;
    const d = depth + eye;
    if (d <= 1e-6) return null;
    const s = 1.35 * Math.min(canvas.width, canvas.height) / d;     // the body's radius fills ~45 % at zoom 1
    return [canvas.width / 2 + xr * s, canvas.height / 2 - up * s, d];
  }

  function line(a, b, colour, width) {
    const p = project(a), q = project(b);
    if (!p || !q) return;
    g.strokeStyle = colour; g.lineWidth = width;
    g.beginPath(); g.moveTo(p[0], p[1]); g.lineTo(q[0], q[1]); g.stroke();
  }

  function drawFloor() {
    const r = box.radius * 1.2, c = box.centre, n = 8;
    for (let i = 0; i <= n; i++) {
      const t = -r + 2 * r * i / n;
      line([c[0] + t, c[1] - r, floor], [c[0] + t, c[1] + r, floor], "#3a3e48", 1);
      line([c[0] - r, c[1] + t, floor], [c[0] + r, c[1] + t, floor], "#3a3e48", 1);
    }
    const o = [c[0] - r, c[1] - r, floor], a = 0.3 * r;   // axes at the floor's corner
    line(o, [o[0] + a, o[1], o[2]], "#e05050", 2);
    line(o, [o[0], o[1] + a, o[2]], "#50c050", 2);
    line(o, [o[0], o[1], o[2] + a], "#5080ff", 2);
  }

  function draw() {
    g.fillStyle = "#1b1d23"; g.fillRect(0, 0, canvas.width, canvas.height);
    drawFloor();
    if (showCams.checked) {
      g.fillStyle = "#aab"; g.font = "11px sans-serif";
      D.cameras.forEach(c => {
        const p = project(c.center);
        if (p) { g.fillRect(p[0] - 4, p[1] - 4, 8, 8); g.fillText(c.name, p[0] + 6, p[1] - 6); }
      });
    }
    let chosen = 0;
    SKELETONS[frame].forEach(s => {
      const pose = s.joints, sel = s.selected, person = PERSONS[s.person];
      const colour = j => person.colour || COLOURS[D.side[j]];
      D.edges.forEach(e => {
        if (pose[e[0]] && pose[e[1]]) line(pose[e[0]], pose[e[1]], colour(e[1]), 3);
      });
      let top = null;
      for (let j = 0; j < J; j++) {
        if (!pose[j]) continue;
        const p = project(pose[j]);
        if (!p) continue;
        if (!top || p[1] < top[1]) top = p;
        g.beginPath(); g.arc(p[0], p[1], sel[j] ? 5 : 4, 0, 2 * Math.PI);
        if (sel[j]) { g.fillStyle = colour(j); g.fill(); g.strokeStyle = "#fff"; g.lineWidth = 1.5; g.stroke(); }
        else { g.strokeStyle = colour(j); g.lineWidth = 1.5; g.stroke(); }
      }
      if (PERSONS.length > 1 && top) {
        g.fillStyle = person.colour; g.font = "12px sans-serif"; g.fillText("id " + person.id, top[0] + 6, top[1] - 8);
      }
      chosen += sel.reduce((a, b) => a + b, 0);
    });
    const people = SKELETONS[frame].length;
    label.textContent = "frame " + D.frames[frame] + "  (" + (frame + 1) + "/" + F + ", " +
      (PERSONS.length > 1 ? people + " persons, " + chosen + "/" + people * J : chosen + "/" + J) + " joints selected)";
  }

  function setFrame(f) { frame = ((f % F) + F) % F; slider.value = frame; draw(); }
  slider.max = F - 1;
  slider.addEventListener("input", () => setFrame(+slider.value));
  play.addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; play.textContent = "Play"; }
    else { timer = setInterval(() => setFrame(frame + 1), 1000 / D.fps); play.textContent = "Pause"; }
  });
  showCams.addEventListener("change", () => { box = bounds(showCams.checked); draw(); });
  let drag = null;
  canvas.addEventListener("pointerdown", e => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("pointermove", e => {
    if (!drag) return;
    yaw += (e.clientX - drag[0]) * 0.01;
    pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY]; draw();
  });
  canvas.addEventListener("wheel", e => {
    e.preventDefault();
    zoom = Math.max(0.2, Math.min(20, zoom * Math.exp(-e.deltaY * 0.001)));
    draw();
  }, {passive: false});
  setFrame(D.start_frame || 0);
})();
"""


def _number(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}g}" if abs(value) < 1e4 else f"{value:.0f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _pose(points: np.ndarray) -> list:
    """(J, 3) -> J x [x, y, z] or null (a joint without a pose)."""
    return [[round(float(v), 4) for v in p] if np.isfinite(p).all() else None for p in points]


def viewer_data(data: RoundData | Sequence[RoundData], rig=None, fps: float | None = None, max_frames: int = 3000,
                start_frame: int | None = None) -> dict:
    """The JSON the viewer embeds: session frame numbers, skeleton edges, joint sides, cameras,
    persons (id and "#rrggbb" colour; null colour for one person, whose joints go by side) and the
    poses. One person: joints (frames x J x [x, y, z] or null) and selected (frames x J 0/1).
    Several: skeletons, per frame one {person (index into persons), joints, selected} per present
    person. Long rounds are subsampled to at most `max_frames` frames (evenly strided)."""
    persons = as_persons(data)
    first = persons[0]
    stride = max(1, math.ceil(first.num_frames / max_frames))
    frames = np.arange(0, first.num_frames, stride)
    cameras = [] if rig is None else [{"name": c.name, "center": [round(float(v), 4) for v in c.center]} for c in rig]
    start = 0 if start_frame is None else int(np.argmin(np.abs(frames - start_frame)))
    several = len(persons) > 1
    payload = {
        "session_id": first.session_id,
        "round": first.round_index,
        "fps": float(fps or 30.0) / stride,
        "frames": [int(first.frame_start + f) for f in frames],
        "start_frame": start,
        "joint_names": list(first.joint_names),
        "side": [joint_side(n)[0] for n in first.joint_names],
        "edges": [list(e) for e in first.edges],
        "persons": [{"id": p.person_id, "colour": person_hex(p.person_id) if several else None} for p in persons],
    }
    if several:
        present = [p.present for p in persons]
        payload["skeletons"] = [[{"person": k, "joints": _pose(p.mean[f]), "selected": p.selected[f].astype(int).tolist()}
                                 for k, p in enumerate(persons) if present[k][f]] for f in frames]
    else:
        payload["joints"] = [_pose(first.mean[f]) for f in frames]
        payload["selected"] = first.selected[frames].astype(int).tolist()
    payload["cameras"] = cameras
    return payload


def _embed_json(value: dict) -> str:
    # "<" escaped so no string in the data can close the <script> element.
    return json.dumps(value, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")


def _joints_table(joints: Sequence[JointFigures], groundtruth: bool) -> str:
    header = ["joint", "selected %", "reprojection px", "mean log det cov"] + (["MPJPE all", "MPJPE selected"] if groundtruth else [])
    rows = [[j.joint, f"{100 * j.selected_fraction:.1f}", _number(j.reprojection_px), _number(j.log_det_cov, 4)]
            + ([_number(j.mpjpe_all), _number(j.mpjpe_selected)] if groundtruth else []) for j in joints]
    return _table(header, rows)


def _limbs_table(lengths: Mapping[str, float], stability: Mapping[str, float]) -> str:
    rows = [[limb, _number(length), _number(stability.get(limb))] for limb, length in lengths.items()]
    return _table(["limb", "length (world units)", "std / median (%)"], rows)


def _folded(summary: str, table: str) -> str:
    """A table shown only when its summary line is opened: the first screen keeps the round's figures."""
    return f"<details><summary>{html.escape(summary)}</summary>{table}</details>"


def _joints_and_limbs(joints: Sequence[JointFigures], lengths: Mapping[str, float], stability: Mapping[str, float],
                      groundtruth: bool) -> list[str]:
    return [_folded(f"Joints ({len(joints)}): selection, reprojection and uncertainty per joint",
                    _joints_table(joints, groundtruth)),
            _folded(f"Limbs ({len(lengths)}): length and its variation over time", _limbs_table(lengths, stability))]


def _persons_table(figures: RoundFigures, groundtruth: bool) -> list[str]:
    header = ["person", "colour", "first frame", "last frame", "frames present", "selected %",
              "reprojection px (all / selected)", "limb-length variation %", "mean log det cov"]
    header += ["MPJPE all / selected"] if groundtruth else []
    rows = [[str(p.person_id), person_hex(p.person_id), str(p.first_frame), str(p.last_frame), str(p.frames_present),
             f"{100 * p.selected_fraction:.1f}", f"{_number(p.reprojection_px)} / {_number(p.reprojection_px_selected)}",
             _number(p.limb_stability_pct_median), _number(p.log_det_cov, 4)]
            + ([f"{_number(p.mpjpe_all)} / {_number(p.mpjpe_selected)}"] if groundtruth else []) for p in figures.persons]
    return ['<section id="persons"><h2>Persons</h2>', _table(header, rows), "</section>"]


def _person_details(figures: RoundFigures, groundtruth: bool) -> list[str]:
    """Per person its frames, then its joints and limbs folded."""
    parts = []
    for p in figures.persons:
        parts += [f'<h2 id="person-{p.person_id}">Person {p.person_id}</h2>',
                  f'<p class="note">frames {p.first_frame}–{p.last_frame} ({p.frames_present} present), '
                  f"{p.empty_frames} without a pose</p>"]
        parts += _joints_and_limbs(p.joints, p.limb_lengths, p.limb_stability_pct, groundtruth)
    return parts


def _figure(name: str, png: bytes, element_id: str = "") -> str:
    b64 = base64.b64encode(png).decode("ascii")
    attribute = f' id="{element_id}"' if element_id else ""
    return (f'<figure{attribute}><img alt="{html.escape(name)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{html.escape(name)}</figcaption></figure>")


def _pictures(pictures: Mapping[str, bytes], notes: Sequence[str]) -> tuple[list[str], list[str]]:
    """The pictures in two sections: first the identity timeline across the page and the frame's
    overlays and 3D plot side by side; then the tall plots over time (uncertainty, selection),
    which the page shows after the 3D view so that they do not push it down."""
    of_the_frame = {k: v for k, v in pictures.items() if k.startswith(("overlay-", "skeleton3d-"))}
    over_time = {k: v for k, v in pictures.items() if k not in of_the_frame and k != TIMELINE_NAME}
    first = ['<section id="pictures"><h2>Pictures</h2><div class="pics">']
    if TIMELINE_NAME in pictures:
        first.append(_figure(TIMELINE_NAME, pictures[TIMELINE_NAME], "identity-timeline"))
    first += [f'<p class="note">{html.escape(note)}</p>' for note in notes]
    if of_the_frame:
        first += ['<div class="grid">', *(_figure(name, png) for name, png in of_the_frame.items()), "</div>"]
    first.append("</div></section>")
    second = []
    if over_time:
        second = ['<section id="over-time"><h2>Over time</h2><div class="pics">',
                  *(_figure(name, png) for name, png in over_time.items()), "</div></section>"]
    return first, second


def identity_health_line(health: IdentityHealth) -> str:
    """The summary's line of identity health: what the identities are made of, with or without
    ground truth (`harvest evaluate` scores them against ground truth with person ids)."""
    parts = [f"{health.tracks} tracks", f"{health.short_tracks} short (< {SHORT_TRACK_FRAMES} frames)",
             f"{health.gaps} gaps"]
    if health.links is not None:
        parts += [f"{health.links} links made ({health.bridged_gaps} across gaps)",
                  f"{health.doubles_merged} doubles merged", f"{health.speed_vetoes} speed vetoes"]
    return ", ".join(parts)


def report_html(data: RoundData | Sequence[RoundData], figures: RoundFigures, pictures: Mapping[str, bytes] | None = None,
                rig=None, fps: float | None = None, max_frames: int = 3000, frame: int | None = None,
                notes: Sequence[str] = ()) -> str:
    """The report as one HTML string (no network references): of one person (a RoundData) or of
    every person of the round (persons table and a section per person). `notes`: lines shown
    above the pictures (e.g. what the overlays are drawn on)."""
    persons = as_persons(data)
    several = len(persons) > 1
    f = figures
    title = f"Harvest report: {f.session_id} round {f.round_index}"
    gt = f.mpjpe_all is not None
    summary = [
        ["frames", f"{f.num_frames} ({f.frame_start}–{f.frame_start + f.num_frames - 1})"],
        ["cameras × joints", f"{f.num_cameras} × {f.num_joints}"],
        ["selected joints", f"{100 * f.selected_fraction:.1f} %"],
        ["empty frames / joints (no evidence, or no pose fits)", f"{f.empty_frames} / {f.empty_joints}"],
        ["median reprojection error (all / selected)", f"{_number(f.reprojection_px)} / {_number(f.reprojection_px_selected)} px"],
        ["median limb-length variation", f"{_number(f.limb_stability_pct_median)} %"],
    ]
    if several:
        summary.insert(1, ["persons (figures pool their present frames)", str(len(persons))])
    if gt:
        summary.append(["MPJPE all / selected (world units)", f"{_number(f.mpjpe_all)} / {_number(f.mpjpe_selected)}"])
    if f.identity is not None:
        summary.append(["identities", identity_health_line(f.identity)])
    if f.total_seconds is not None:
        summary.append(["total stage time", f"{_number(f.total_seconds)} s"])
    viewer_note = "Drag to orbit, wheel to zoom. Filled: selected (harvested) joints; hollow: not selected."
    if several:
        viewer_note += " Each person in the colour of its id."
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        '<section id="summary"><h2>Summary</h2>', _table(["figure", "value"], summary), "</section>",
    ]
    # How the harvest went comes first: the figures, who is there when, the pictures of a frame and
    # the 3D view; the plots over time and the long per-joint and per-limb tables (folded) follow.
    if several:
        parts += _persons_table(f, gt)
    pictures_first, pictures_over_time = _pictures(pictures, notes) if pictures else ([], [])
    parts += pictures_first
    parts += [
        '<section id="viewer-section"><h2>3D viewer</h2>',
        f'<p class="note">{html.escape(viewer_note)}</p>',
        '<canvas id="viewer" width="900" height="560"></canvas>',
        '<div class="controls"><button id="play" type="button">Play</button> '
        '<input id="frame" type="range" min="0" max="0" value="0" step="1"> <span id="frame-label"></span> '
        '<label><input id="cameras" type="checkbox"> cameras</label></div></section>',
        *pictures_over_time,
        '<section id="details">',
    ]
    if several:
        parts += _person_details(f, gt)
    else:
        parts += ["<h2>Joints and limbs</h2>", *_joints_and_limbs(f.joints, f.limb_lengths, f.limb_stability_pct, gt)]
    if f.stage_seconds:
        parts += ["<h2>Stages</h2>", _table(["stage", "seconds"], [[k, _number(v)] for k, v in f.stage_seconds.items()])]
    parts.append("</section>")
    data_json = _embed_json(viewer_data(persons, rig, fps, max_frames, frame))
    parts += [f'<script type="application/json" id="{DATA_ELEMENT_ID}">{data_json}</script>',
              f"<script>{_VIEWER_JS}</script>", "</body></html>"]
    return "\n".join(parts)


def write_report_html(text: str, target: str | os.PathLike) -> str:
    """Write the report: atomically (temp file, then rename) for local paths, via fsspec otherwise."""
    return write_bytes(text.encode("utf-8"), target)
