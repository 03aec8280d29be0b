"""BVH (Biovision hierarchy) motion files of a finished round, one per person, for animation tools
(Blender, Maya, MotionBuilder, Unity).

    export_bvh_persons(store_uri, "room", "bvh/", fps=30)   # [bvh/room_P0.bvh, bvh/room_P3.bvh, ...]

Skeleton. The hierarchy is the skeleton's pictorial-structures tree, re-rooted at a virtual root
`pelvis` at the midpoint of the skeleton's two `root_joints` (COCO-17: the hips), with the two hips
hanging off it and the rest of the tree off them. A skeleton whose root joints are not two joints
joined by a limb is rooted at its one root joint (or its tree's root) instead. Each bone's rest
offset has the person's own limb length (the round's `limb_lengths`; a limb without one takes the
median of its observed lengths); the hips sit half the hip width either side of the root. The
rest pose is a T-pose (arms out sideways, legs and torso straight, the head above the shoulders)
facing the file's forward axis; joints whose names the COCO-17 template lacks continue their
parent's bone.

A BVH joint's rotation turns all of its children's offsets, so a joint whose bones branch (COCO-17:
each hip to its knee and its shoulder, the left shoulder to its elbow and the nose, the nose to
the eyes) aims its first bone itself and each further bone through a zero-offset joint
`<joint>_to_<child>` of its own at the same place: every bone has its own rotation and points
exactly where the harvest's joints point.

Rotations, per frame:

* the root: the body frame, x along right hip -> left hip, y up, the component of hip midpoint ->
  shoulder midpoint across the hip axis (the world's up where the shoulders are missing), z their
  cross product (forward); it fixes the twist of the whole body;
* every other joint: the minimal swing (about the normal of the two directions) that takes its
  bone's rest direction to the observed bone direction, both in its parent's frame: no twist of
  its own about the bone.

A skeleton rooted at a real joint turns that root by the minimal swing from the file's axes.
Written as Euler angles in degrees, channels `Zrotation Xrotation Yrotation` in that order
(intrinsic: R = Rz(z) Rx(x) Ry(y), the order of most BVH files), unwrapped across frames; the
root adds `Xposition Yposition Zposition` first and has a zero OFFSET, so its position channels are
its position. A frame where the person is absent, or where a bone's joints are NaN, holds the last
known value of each channel (the root's position and rotation, each joint's local rotation; before
the first known value the first one, and a bone never seen the rest pose). Every joint's mean is
used, selected or not: an animation has no missing values.

Axes and units: our world is Z up (Pose2Sim/Anipose and Qualisys calibrations). `up="y"` (the BVH
default, Blender's importer's default too): file (X, Y, Z) = world (y, z, x), the axes of the TRC
export, with the rest pose facing +Z; `up="z"`: file axes = world axes, facing -Y (Blender's own
convention; its importer with Forward: Y, Up: Z leaves the axes as they are). `units="m"` writes
world units as they are (metres for those calibrations), `units="cm"` multiplies them by 100.
Frame Time = 1 / fps; the file's first frame is the round's first.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harvest_tasks.geometry.bone_rotation import body_axes, euler_zxy, swing_rotation
from harvest_tasks.products.exports._common import ExportError, atomic_file, local_target
from harvest_tasks.products.exports.trc import POSE2SIM_PERMUTATION
from harvest_tasks.products.rounds import RoundData, read_finished_persons
from storage_schemas.skeleton import Skeleton

UP_AXES = ("y", "z")
UNITS = {"m": 1.0, "cm": 100.0}
ROOT_NAME = "pelvis"
ROTATION_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
# Length of a bone never observed and without a limb length, in world units: it only shapes the
# rest pose, since its rotation is never known.
UNSEEN_BONE_LENGTH = 0.1
# End Site of a leaf joint: this share of its bone's length further along the bone's rest direction.
END_SITE_SHARE = 0.25

# T-pose of a COCO-17 body, (left, up, forward) metres about the hip midpoint: only the directions
# between joints are used, as rest directions.
T_POSE = {
    "left_hip": (0.10, 0.0, 0.0), "right_hip": (-0.10, 0.0, 0.0),
    "left_knee": (0.10, -0.45, 0.0), "right_knee": (-0.10, -0.45, 0.0),
    "left_ankle": (0.10, -0.90, 0.0), "right_ankle": (-0.10, -0.90, 0.0),
    "left_shoulder": (0.18, 0.50, 0.0), "right_shoulder": (-0.18, 0.50, 0.0),
    "left_elbow": (0.46, 0.50, 0.0), "right_elbow": (-0.46, 0.50, 0.0),
    "left_wrist": (0.72, 0.50, 0.0), "right_wrist": (-0.72, 0.50, 0.0),
    "nose": (0.0, 0.68, 0.10),
    "left_eye": (0.035, 0.72, 0.08), "right_eye": (-0.035, 0.72, 0.08),
    "left_ear": (0.075, 0.70, 0.0), "right_ear": (-0.075, 0.70, 0.0),
}
# The joints whose midpoint gives the root's up direction, when the skeleton has them.
SHOULDERS = ("left_shoulder", "right_shoulder")


# --- frames without a pose -------------------------------------------------------------------


def hold_last(values: np.ndarray, valid: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """(F, ...) values and (F,) their frames' validity -> (F, ...) each invalid frame takes the last
    valid frame's value, those before the first valid frame the first one's; `rest` (...) where no
    frame is valid."""
    if not valid.any():
        return np.broadcast_to(rest, values.shape).copy()
    index = np.where(valid, np.arange(len(valid)), -1)
    index = np.maximum.accumulate(index)
    index[index < 0] = int(np.argmax(valid))
    return values[index]


def unwrap_degrees(angles: np.ndarray) -> np.ndarray:
    """(F, ...) angles in degrees -> the same rotations without jumps of more than 180 degrees
    between consecutive frames (so that animation curves interpolate along the short way)."""
    return np.degrees(np.unwrap(np.radians(angles), axis=0))


# --- the hierarchy ----------------------------------------------------------------------------


@dataclass(frozen=True)
class BvhJoint:
    """One joint of the file's hierarchy, in the file's (depth-first) order."""

    name: str
    parent: int  # index in the hierarchy, -1 for the root
    at: int  # the skeleton joint at its place; -1 for the virtual root
    aims: int  # the skeleton joint its rotation aims its bone at; -1 for none
    bone: tuple[int, int] | None  # (from, to) skeleton joints of the bone that is its offset; None: zero offset
    offset_share: float  # share of that bone's length in its offset (the hips: half the hip width)
    rest: tuple[float, float, float]  # direction of its offset in the rest pose, body axes (left, up, forward)


@dataclass(frozen=True)
class BvhHierarchy:
    joints: tuple[BvhJoint, ...]
    hips: tuple[int, int] | None  # (left, right) skeleton joints of the virtual root; None: a real root
    shoulders: tuple[int, int] | None  # skeleton joints whose midpoint gives the root's up direction

    def children(self, index: int) -> list[int]:
        return [i for i, j in enumerate(self.joints) if j.parent == index]


def _rest_direction(skeleton: Skeleton, parent: int, child: int, incoming: tuple[float, float, float]) -> tuple:
    names = skeleton.joint_names
    if names[parent] in T_POSE and names[child] in T_POSE:
        step = np.subtract(T_POSE[names[child]], T_POSE[names[parent]])
        return tuple(float(v) for v in step / np.linalg.norm(step))
    return incoming


def _bvh_name(name: str, taken: set[str]) -> str:
    """A name a BVH reader splits as one token and no other joint of the file has."""
    name = "_".join(name.split())
    while name in taken:
        name += "_"
    taken.add(name)
    return name


def bvh_hierarchy(skeleton: Skeleton) -> BvhHierarchy:
    """The file's hierarchy of a skeleton (see the module doc): the tree re-rooted at the virtual
    root between the two root joints, with a zero-offset joint for each further bone of a branch."""
    neighbours: dict[int, list[int]] = {j: [] for j in range(skeleton.num_joints)}
    for p, c in skeleton.edge_indices:
        neighbours[p].append(c)
        neighbours[c].append(p)
    pair = [skeleton.index(n) for n in skeleton.root_joints]
    hips = (pair[0], pair[1]) if len(pair) == 2 and pair[1] in neighbours[pair[0]] else None
    shoulders = (tuple(skeleton.index(n) for n in SHOULDERS)
                 if hips is not None and all(n in skeleton.joint_names for n in SHOULDERS) else None)
    taken = set(skeleton.joint_names)
    joints: list[BvhJoint] = []
    up = (0.0, 1.0, 0.0)

    def add(joint: int, came_from: int, holder: int, bone, share: float, rest) -> None:
        children = [c for c in neighbours[joint] if c != came_from and (hips is None or {joint, c} != set(hips))]
        here = len(joints)
        joints.append(BvhJoint("_".join(skeleton.joint_names[joint].split()), holder, joint,
                               children[0] if children else -1, bone, share, rest))
        # the bones out of the root and the hips start afresh: pointing up unless the template says
        # otherwise (a hip's incoming bone is the sideways half of the pelvis)
        incoming = up if bone is None or (hips is not None and joint in hips) else rest
        for k, child in enumerate(children):
            parent = here
            if k:
                parent = len(joints)
                name = _bvh_name(f"{skeleton.joint_names[joint]}_to_{skeleton.joint_names[child]}", taken)
                joints.append(BvhJoint(name, here, joint, child, None, 0.0, (0.0, 0.0, 0.0)))
            add(child, joint, parent, (joint, child), 1.0, _rest_direction(skeleton, joint, child, incoming))

    if hips is not None:
        joints.append(BvhJoint(_bvh_name(ROOT_NAME, taken), -1, -1, -1, None, 0.0, (0.0, 0.0, 0.0)))
        add(hips[0], hips[1], 0, (hips[1], hips[0]), 0.5, (1.0, 0.0, 0.0))
        add(hips[1], hips[0], 0, (hips[0], hips[1]), 0.5, (-1.0, 0.0, 0.0))
    else:
        root = skeleton.index(skeleton.root_joints[0]) if len(pair) == 1 else skeleton.index(skeleton.root)
        add(root, -1, -1, None, 0.0, (0.0, 0.0, 0.0))
    return BvhHierarchy(tuple(joints), hips, shoulders)


# --- axes, lengths, motion ----------------------------------------------------------------------


def world_to_bvh_matrix(up: str) -> np.ndarray:
    """(3, 3) A with file coordinates = A @ world coordinates (a proper rotation)."""
    if up not in UP_AXES:
        raise ExportError(f"BVH up axis must be one of {', '.join(UP_AXES)}, got {up!r}")
    return np.eye(3)[list(POSE2SIM_PERMUTATION)] if up == "y" else np.eye(3)


def body_to_bvh_matrix(up: str) -> np.ndarray:
    """(3, 3) columns: the body axes (left, up, forward) of the rest pose in file coordinates."""
    if up not in UP_AXES:
        raise ExportError(f"BVH up axis must be one of {', '.join(UP_AXES)}, got {up!r}")
    return np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).T if up == "y" \
        else np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]).T


def bone_lengths(joints: np.ndarray, limb_lengths: np.ndarray | None,
                 skeleton: Skeleton) -> dict[tuple[int, int], float]:
    """{(a, b): length} of every limb of the tree, both ways round, in the units of `joints`
    (F, J, 3): the person's own limb length (limb_lengths (J,), the limb from each joint's parent),
    else the median observed length, else UNSEEN_BONE_LENGTH."""
    lengths = {}
    for p, c in skeleton.edge_indices:
        length = np.nan if limb_lengths is None else float(limb_lengths[c])
        if not (np.isfinite(length) and length > 0):
            observed = np.linalg.norm(joints[:, c] - joints[:, p], axis=-1)
            observed = observed[np.isfinite(observed) & (observed > 0)]
            length = float(np.median(observed)) if observed.size else UNSEEN_BONE_LENGTH
        lengths[p, c] = lengths[c, p] = length
    return lengths


@dataclass
class BvhMotion:
    hierarchy: BvhHierarchy
    offsets: np.ndarray  # (N, 3) each joint's rest offset, file axes and units
    positions: np.ndarray  # (F, 3) the root's position, file axes and units
    local: np.ndarray  # (F, N, 3, 3) each joint's rotation in its parent's frame


def bvh_motion(points: np.ndarray, hierarchy: BvhHierarchy, lengths: dict[tuple[int, int], float],
               body_to_file: np.ndarray) -> BvhMotion:
    """The hierarchy's offsets and each frame's root position and local rotations from (F, J, 3)
    joints in file axes and units (NaN: missing; an absent person's frames are all NaN), bone
    lengths in the same units, and the rest pose's body axes in file coordinates (3, 3)."""
    num_frames = len(points)
    joints = hierarchy.joints
    rest = np.array([j.rest for j in joints]) @ body_to_file.T
    offsets = np.array([rest[i] * (j.offset_share * lengths[j.bone] if j.bone else 0.0) for i, j in enumerate(joints)])
    file_up = body_to_file[:, 1]
    local = np.empty((num_frames, len(joints), 3, 3))
    world = np.empty_like(local)
    root_rotation = None
    if hierarchy.hips is not None:
        left, right = points[:, hierarchy.hips[0]], points[:, hierarchy.hips[1]]
        position = (left + right) / 2
        hint = np.broadcast_to(file_up, position.shape)
        if hierarchy.shoulders is not None:
            towards = (points[:, hierarchy.shoulders[0]] + points[:, hierarchy.shoulders[1]]) / 2 - position
            hint = np.where(np.isfinite(towards).all(-1, keepdims=True), towards, hint)
        axes = body_axes(left - right, hint)
        # shoulders (or up) along the hip axis: up from the file's up, failing that its forward axis
        for fallback in (file_up, body_to_file[:, 2]):
            axes = np.where(np.isfinite(axes).all((-1, -2), keepdims=True), axes, body_axes(left - right, fallback))
        root_rotation = axes @ body_to_file.T  # takes the rest pose's body axes onto the observed ones
    else:
        position = points[:, joints[0].at]
    positions = hold_last(position, np.isfinite(position).all(-1), np.zeros(3))
    for i, joint in enumerate(joints):
        parent = world[:, joint.parent] if joint.parent >= 0 else np.broadcast_to(np.eye(3), (num_frames, 3, 3))
        if i == 0 and root_rotation is not None:
            rotation = root_rotation
        elif joint.aims < 0:
            rotation = np.broadcast_to(np.eye(3), (num_frames, 3, 3))
        else:
            aimed = next(k for k in hierarchy.children(i) if joints[k].at == joint.aims)
            direction = points[:, joint.aims] - points[:, joint.at]
            rotation = swing_rotation(rest[aimed], np.einsum("fji,fj->fi", parent, direction))  # parent^T direction
        local[:, i] = hold_last(rotation, np.isfinite(rotation).all((-1, -2)), np.eye(3))
        world[:, i] = parent @ local[:, i]
    return BvhMotion(hierarchy, offsets, positions, local)


def _number(value: float) -> str:
    text = f"{value:.6f}"
    return "0.000000" if text == "-0.000000" else text


def bvh_text(motion: BvhMotion, fps: float) -> str:
    """The BVH file of a motion: HIERARCHY with the offsets, MOTION with one line per frame."""
    joints = motion.hierarchy.joints
    lines = ["HIERARCHY"]

    def write(index: int, depth: int) -> None:
        joint, pad = joints[index], "\t" * depth
        channels = (POSITION_CHANNELS if index == 0 else ()) + ROTATION_CHANNELS
        lines.append(f"{pad}{'ROOT' if index == 0 else 'JOINT'} {joint.name}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}\tOFFSET {' '.join(_number(v) for v in motion.offsets[index])}")
        lines.append(f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}")
        children = motion.hierarchy.children(index)
        for child in children:
            write(child, depth + 1)
        if not children:
            incoming = motion.offsets[index]
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{",
                      f"{pad}\t\tOFFSET {' '.join(_number(v) for v in END_SITE_SHARE * incoming)}", f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    write(0, 0)
    angles = unwrap_degrees(euler_zxy(motion.local))  # (F, N, 3)
    lines += ["MOTION", f"Frames: {len(motion.positions)}", f"Frame Time: {1.0 / fps:.10g}"]
    for position, frame in zip(motion.positions, angles):
        lines.append(" ".join(_number(v) for v in np.concatenate([position, frame.reshape(-1)])))
    return "\n".join(lines) + "\n"


def person_bvh(joints: np.ndarray, present: np.ndarray, limb_lengths: np.ndarray | None, skeleton: Skeleton,
               fps: float, up: str = "y", units: str = "m") -> str:
    """The BVH file of one person: (F, J, 3) world joints (NaN: missing), (F,) the frames it is
    present in, (J,) its limb lengths (the limb from each joint's parent, world units)."""
    if units not in UNITS:
        raise ExportError(f"BVH units must be one of {', '.join(UNITS)}, got {units!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise ExportError(f"BVH needs a positive frame rate, got {fps}")
    scale = UNITS[units]
    joints = np.array(joints, float)
    joints[~np.asarray(present, bool)] = np.nan
    points = scale * joints @ world_to_bvh_matrix(up).T
    lengths = {bone: scale * length for bone, length in bone_lengths(joints, limb_lengths, skeleton).items()}
    return bvh_text(bvh_motion(points, bvh_hierarchy(skeleton), lengths, body_to_bvh_matrix(up)), fps)


def bvh_person_path(out_dir: Path, session_id: str, person_id: int) -> Path:
    """Person `person_id`'s file: `<out_dir>/<session_id>_P<id>.bvh`."""
    return out_dir / f"{session_id}_P{person_id}.bvh"


def round_person_bvh(data: RoundData, fps: float, up: str = "y", units: str = "m") -> str:
    return person_bvh(data.mean, data.present, data.limb_lengths, data.skeleton, fps, up, units)


def export_bvh_persons(store_uri: str | os.PathLike, session_id: str, out: str | os.PathLike, round_index: int = 0,
                       fps: float | None = None, session=None, up: str = "y", units: str = "m") -> list[Path]:
    """Write every person's BVH file into the folder `out` (made if missing; its other files are
    left alone) and return their paths in the order of the persons table; fps from `fps` or the
    session's manifest. Refuses a bad option, an `out` that is a file and an unfinished round
    before anything is written."""
    world_to_bvh_matrix(up)
    if units not in UNITS:
        raise ExportError(f"BVH units must be one of {', '.join(UNITS)}, got {units!r}")
    out = local_target(out, "BVH")
    if out.exists() and not out.is_dir():
        raise ExportError(f"BVH export writes a folder of files, one per person, and {out} is a file")
    persons = read_finished_persons(str(store_uri), session_id, round_index)
    if fps is None and session is not None:
        fps = session.manifest.fps
    if fps is None or not fps > 0:
        raise ExportError(f"session {session_id} has no frame rate: set fps in its session.toml (BVH needs Frame Time)")
    files = [(bvh_person_path(out, session_id, data.person_id), round_person_bvh(data, float(fps), up, units))
             for data in persons]
    for path, text in files:
        with atomic_file(path) as temporary:
            temporary.write_text(text)
    return [path for path, _ in files]
