"""Each 2D person's own heatmaps of one view, cut out of the full-frame bottom-up maps onto a crop
around it (`view_people_crops`, `view_crop`): a cell keeps the map's value where it is nearer to
the person's own joint than to anyone else's, so that another person's peak cannot pull its
pictorial structures; the kept peaks are widened to the PS grid where narrower.
"""

from __future__ import annotations

import functools

import numpy as np

from harvest_tasks.fusion.peaks import apply_affine, invert_affine
from storage_schemas.configs import BottomUpConfig, PersonPSConfig


def view_people_crops(heatmaps: np.ndarray, roi: np.ndarray, people: np.ndarray,
                      config: BottomUpConfig = BottomUpConfig(),
                      crop: PersonPSConfig = PersonPSConfig(),
                      grouped: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every 2D person's crop of one view: heatmaps (J, H, W), roi (2, 3), people (K, J, 3) the view's
    2D people (NaN rows past them), grouped (K, J) bool whether the grouping found each person's
    joints in 3D (`view_crop`) -> crops (K, J, S, S) float32 and their rois (K, 2, 3), NaN for a
    row without a person: `view_crop` of each person against all the others."""
    people = np.asarray(people, dtype=np.float64)
    size = crop.heatmap_size
    crops = np.zeros((len(people), people.shape[1], size, size), np.float32)
    crop_rois = np.full((len(people), 2, 3), np.nan)
    for k in np.flatnonzero(np.isfinite(people[..., :2]).all(-1).any(-1)):
        crops[k], crop_rois[k] = view_crop(heatmaps, roi, people[k], np.delete(people, k, axis=0), config, crop,
                                           None if grouped is None else grouped[k])
    return crops, crop_rois


def view_crop(heatmaps: np.ndarray, roi: np.ndarray, own: np.ndarray, others: np.ndarray,
              config: BottomUpConfig = BottomUpConfig(),
              crop: PersonPSConfig = PersonPSConfig(),
              grouped: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One person's heatmaps of one view, on a crop around it.

    heatmaps (J, H, W), roi (2, 3) image -> heatmap affine, own (J, 3) the person's 2D joints there
    (x, y px, score; NaN where it has none, at least one seen), others (K, J, 3) the view's other 2D
    people, grouped (J,) bool whether the grouping found each of the person's joints in 3D (in
    any view; None: those it has in this view) -> crop (J, S, S) float32 and its roi (2, 3). A cell
    keeps the full-frame map's value where it is nearer (image px) to the person's own joint than
    to any other person's same joint, and within `config.mask_radius` full-frame cells of it. For
    a joint the grouping did not find (with `config.unowned_evidence`), the cells inside the
    person's own box farther than twice that radius from every other person's same joint; zero
    elsewhere: a joint the grouping found in other views only stays blank here, as the views
    that saw it place it.

    The crop is a square of S = `crop.heatmap_size` cells around the person's own joints
    (`crop.crop_margin` of their extent on each side), at the full-frame maps' own resolution where
    that covers them (a copy of the cells, no resampling) and coarser, sampled bilinearly, where
    the person is larger: the PS then samples S^2 cells per map, not the whole frame's. The kept
    cells' peaks are then widened to `crop.heatmap_sigma` crop cells where narrower (`_widened`).
    """
    size = crop.heatmap_size
    out = np.zeros((heatmaps.shape[0], size, size), np.float32)
    seen = np.isfinite(own[:, :2]).all(-1)
    joints_uv = apply_affine(roi, own[:, :2])  # (J, 2) full-frame cells, NaN where unseen
    low, high = joints_uv[seen].min(0), joints_uv[seen].max(0)
    scale = max(float((high - low).max()) * (1 + 2 * crop.crop_margin) / size, 1.0)
    origin = (low + high) / 2 - scale * (size - 1) / 2
    if scale == 1.0:
        origin = np.round(origin)  # whole cells: the crop is a copy of the full-frame cells
    # crop cell (i, k) <- full-frame cell origin + scale (i, k); the crop's roi composes that.
    crop_roi = np.concatenate([roi[:, :2] / scale, ((roi[:, 2] - origin) / scale)[:, None]], axis=1)
    cell_px = 1.0 / np.sqrt(abs(np.linalg.det(roi[:, :2])))
    image_from_heatmap = invert_affine(roi)
    # Only cells within mask_radius of the own joint can be kept: each seen joint's window of
    # them, all joints at once (jw, the seen joints; r, q the window's rows and columns).
    reach = int(np.ceil(config.mask_radius / scale)) + 1
    joints = np.flatnonzero(seen)
    offsets = np.arange(-reach, reach + 1)
    centre = np.rint((joints_uv[joints] - origin) / scale).astype(np.int64)  # (jw, 2) crop cells
    columns, rows = centre[:, 0, None] + offsets, centre[:, 1, None] + offsets  # (jw, w)
    samples = _bilinear_windows(heatmaps, joints, origin[1] + scale * rows, origin[0] + scale * columns)
    u = np.broadcast_to((origin[0] + scale * columns)[:, None, :], samples.shape)
    v = np.broadcast_to((origin[1] + scale * rows)[:, :, None], samples.shape)
    cells_px = apply_affine(image_from_heatmap, np.stack([u, v], axis=-1))  # (jw, w, w, 2)
    own_distance = np.linalg.norm(cells_px - own[joints, None, None, :2], axis=-1)
    nearest_other = np.full_like(own_distance, np.inf)
    for other in others[:, joints, :2]:  # (jw, 2) one other person's joints, NaN where unseen
        distance = np.linalg.norm(cells_px - other[:, None, None], axis=-1)
        np.fmin(nearest_other, distance, out=nearest_other)  # fmin: a NaN (unseen) joint is no rival
    keep = (own_distance < nearest_other) & (own_distance <= config.mask_radius * cell_px)
    inside = ((rows >= 0) & (rows < size))[:, :, None] & ((columns >= 0) & (columns < size))[:, None, :]
    kept = keep & inside
    index = np.nonzero(kept)
    out[joints[index[0]], rows[index[0], index[1]], columns[index[0], index[2]]] = samples[kept]
    # Only a joint the grouping found nowhere: where other views place it, this view's unowned
    # cells add more spurious peaks and other people's missed joints than help (the synthetic
    # scenes, docs/method.md).
    missing = np.flatnonzero(~(seen if grouped is None else np.asarray(grouped, bool) | seen))
    if config.unowned_evidence and len(missing):
        # Whatever of its map in the crop no other person's same joint owns (farther than twice
        # mask_radius from it), for the PS to find.
        whole = np.broadcast_to(np.arange(size), (len(missing), size))
        samples = _bilinear_windows(heatmaps, missing, origin[1] + scale * whole, origin[0] + scale * whole)
        grid = origin + scale * np.stack(np.meshgrid(np.arange(size), np.arange(size)), axis=-1)  # (S, S, 2) u, v
        cells_px = apply_affine(image_from_heatmap, grid)
        nearest_other = np.full(samples.shape, np.inf)
        for other in others[:, missing, :2]:
            np.fmin(nearest_other, np.linalg.norm(cells_px[None] - other[:, None, None], axis=-1), out=nearest_other)
        # ... and only inside the person's own box in the view, where its own joints are.
        box_low = (low - origin) / scale - config.mask_radius / scale
        box_high = (high - origin) / scale + config.mask_radius / scale
        crop_cells = np.stack(np.meshgrid(np.arange(size), np.arange(size)), axis=-1)
        in_box = ((crop_cells >= box_low) & (crop_cells <= box_high)).all(-1)
        # Twice the radius: the tails of another person's peak are its too.
        unowned = (nearest_other > 2 * config.mask_radius * cell_px) & in_box[None]
        out[missing] = np.where(unowned, samples, 0)
    return _widened(out, crop.heatmap_sigma), crop_roi


def _widened(maps: np.ndarray, sigma: float) -> np.ndarray:
    """maps (J, S, S), each map's peak widened to about `sigma` cells where it is narrower, its
    maximum kept. A bottom-up model's peak (a few image pixels) on a crop coarser than its maps is
    narrower than the PS grid's voxels and falls between the voxel centres its unaries are sampled
    at; the keypoint path draws its peaks `person_heatmaps.heatmap_sigma` wide. A peak's own width
    is read off the map at its maximum (a Gaussian's ratio to its neighbours), and the blur adds
    only what is missing: a map already that wide is left as it is. The blur is scipy's
    `gaussian_filter` (constant mode, truncated at 3 sigma) as a band matrix, all maps at once."""
    out = np.array(maps, dtype=np.float32)
    num_maps, size = maps.shape[0], maps.shape[-1]
    flat = out.reshape(num_maps, -1)
    top = flat.max(axis=1)
    v, u = np.divmod(flat.argmax(axis=1), size)
    neighbour_sum, neighbour_count = np.zeros(num_maps), np.zeros(num_maps)
    for dv, du in ((0, -1), (0, 1), (-1, 0), (1, 0)):
        inside = (v + dv >= 0) & (v + dv < size) & (u + du >= 0) & (u + du < size)
        neighbour_sum += np.where(inside, out[np.arange(num_maps), np.clip(v + dv, 0, size - 1),
                                              np.clip(u + du, 0, size - 1)], 0.0)
        neighbour_count += inside
    ratio = np.clip(neighbour_sum / np.maximum(neighbour_count, 1) / np.maximum(top, 1e-30), 1e-6, 1 - 1e-6)
    ratio = np.where(neighbour_count > 0, ratio, 1e-6)
    own_width = np.sqrt(-0.5 / np.log(ratio))
    blur = np.sqrt(np.maximum(sigma**2 - own_width**2, 0.0))
    widen = np.flatnonzero((top > 0) & (blur >= 0.25))  # a blur under a quarter cell moves nothing
    if not len(widen):
        return out
    # The blur to a hundredth of a cell: maps of one peak width share one band matrix.
    blurs, which = np.unique(np.round(blur[widen], 2), return_inverse=True)
    band = np.stack([_gaussian_band(float(b), size) for b in blurs])[which.ravel()]  # (n, S, S), symmetric
    blurred = band @ out[widen] @ band
    peak = np.maximum(blurred.reshape(len(widen), -1).max(axis=1), 1e-30)
    out[widen] = (blurred * (top[widen] / peak)[:, None, None]).astype(np.float32)
    return out


@functools.lru_cache(maxsize=1024)
def _gaussian_band(sigma: float, size: int) -> np.ndarray:
    """(S, S) float32, the matrix of scipy's 1D `gaussian_filter` (constant mode, zero outside, the
    kernel truncated at radius int(3 sigma + 0.5) and normalised over it); cached, as a session's
    crops share a few widths (read-only: shared between calls)."""
    radius = int(3.0 * sigma + 0.5)
    offset = np.arange(size)[:, None] - np.arange(size)[None]
    steps = np.arange(-radius, radius + 1)
    weights = np.exp(-0.5 * (offset / sigma) ** 2) * (np.abs(offset) <= radius)
    band = (weights / np.exp(-0.5 * (steps / sigma) ** 2).sum()).astype(np.float32)
    band.flags.writeable = False
    return band


def _bilinear_windows(maps: np.ndarray, joints: np.ndarray, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """maps (J, H, W) sampled bilinearly on one window per joint: joints (N,), rows (N, R) and
    columns (N, Q) fractional map positions -> (N, R, Q) float32, zero outside the map. Whole-cell
    positions give the cells themselves. Gathers before widening to float32: the maps may be a
    whole frame of float16."""
    height, width = maps.shape[-2:]
    row_base, column_base = np.floor(rows).astype(np.int64), np.floor(columns).astype(np.int64)
    row_fraction, column_fraction = rows - row_base, columns - column_base
    out = np.zeros((len(joints), rows.shape[1], columns.shape[1]), np.float32)
    for row_step, row_weight in ((0, 1 - row_fraction), (1, row_fraction)):
        row = row_base + row_step
        row_weight = np.where((row >= 0) & (row < height), row_weight, 0.0)
        for column_step, column_weight in ((0, 1 - column_fraction), (1, column_fraction)):
            column = column_base + column_step
            column_weight = np.where((column >= 0) & (column < width), column_weight, 0.0)
            values = maps[joints[:, None, None], np.clip(row, 0, height - 1)[:, :, None],
                          np.clip(column, 0, width - 1)[:, None, :]].astype(np.float32)
            out += values * (row_weight[:, :, None] * column_weight[:, None, :]).astype(np.float32)
    return out
