"""Faults in a session's inputs and in the store, through the stage functions: frames and joints
without a possible pose, missing and corrupt chunks, a store whose creation was cut short, bad
heatmaps and ROIs refused before anything is written."""

import os
import shutil

import numpy as np
import pytest
import zarr

from harvest_tasks import stages
from harvest_tasks.session.loading import load_session
from harvest_tasks.evidence.heatmap_checks import HeatmapError
from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.layout import STORE_FORMAT_VERSION, open_session
from harvest_tasks.store.reads import ChunkError
from harvest_tasks.products.rounds import read_finished_round
from harvest_tasks.synthetic.scenes import make_synthetic_session, write_heatmap_store
from storage_schemas.configs import PipelineConfig

# Small and quick: 16 frames in chunks of 4 on a 32-voxel grid.
CONFIG = PipelineConfig(chunk_frames=4, fusion={"grid_size": 32}, limbs={"refine_passes": 0})
NUM_FRAMES = 16
ROUND_ARRAYS = ("heatmaps", "rois", "cubes", "limb_lengths", "mean", "cov", "marginals", "selected")


def context(session_path, store, config=CONFIG):
    return stages.HarvestContext(load_session(session_path), str(store), config)


def run_all(session_path, store, config=CONFIG):
    ctx = context(session_path, store, config)
    return ctx, {r.stage: r for r in stages.run_all_stages(ctx)}


def rewrite_heatmaps(session_path, edit):
    """Apply `edit(heatmaps, rois)` (in place, numpy) to a session's heatmaps.zarr."""
    source = zarr.open_group(str(session_path / "heatmaps.zarr"), mode="r")
    heatmaps, rois = source["heatmaps"][:], source["rois"][:]
    names = (list(source.attrs["joint_names"]), list(source.attrs["camera_names"]))
    edit(heatmaps, rois)
    write_heatmap_store(session_path / "heatmaps.zarr", heatmaps, rois, *names)


def files_under(path):
    return sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file()) if path.exists() else []


def chunk_file(store, array, block):
    """The file of axis-0 block `block` of a round-0 array of session `walk` (other axes: one chunk)."""
    group = zarr.open_group(str(store / "walk.zarr" / "round-0"), mode="r")
    coords = (block,) + (0,) * (group[array].ndim - 1)
    return store / "walk.zarr" / "round-0" / array / group[array].metadata.encode_chunk_key(coords)


def corrupt(path, how):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if how == "truncated" else os.urandom(len(data)))


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished harvest of a clean session: (session path, store)."""
    root = tmp_path_factory.mktemp("finished")
    synthetic = make_synthetic_session(root / "walk", num_frames=NUM_FRAMES, seed=5, heatmap_size=32)
    run_all(synthetic.path, root / "store")
    return synthetic.path, root / "store"


@pytest.fixture
def finished_copy(finished, tmp_path):
    session_path, store = finished
    shutil.copytree(store, tmp_path / "store")
    return session_path, tmp_path / "store"


@pytest.fixture(scope="module")
def without_evidence(tmp_path_factory):
    """A harvest where frame 5 has all-zero heatmaps in every view, joint 9 of frame 2 has none in
    any view, and the input chunk of frames 8-15 is missing (reads back as zeros)."""
    root = tmp_path_factory.mktemp("no-evidence")
    synthetic = make_synthetic_session(root / "walk", num_frames=NUM_FRAMES, seed=5, heatmap_size=32)

    def blank(heatmaps, rois):
        heatmaps[5] = 0
        heatmaps[2, :, 9] = 0

    rewrite_heatmaps(synthetic.path, blank)
    (synthetic.path / "heatmaps.zarr" / "heatmaps" / "c" / "1" / "0" / "0" / "0" / "0").unlink()  # frames 8-15
    ctx, results = run_all(synthetic.path, root / "store")
    return synthetic, ctx, results


@pytest.mark.slow
def test_frames_and_joints_without_evidence_are_empty(without_evidence):
    _, ctx, _ = without_evidence
    mean, cov = ctx.round["mean"][:, 0], ctx.round["cov"][:, 0]
    empty = ~np.isfinite(mean).all(axis=-1)
    expected = np.zeros(empty.shape, bool)
    expected[5] = expected[8:] = True
    expected[2, 9] = True
    assert np.array_equal(empty, expected)
    assert np.isnan(cov[expected]).all()
    assert (ctx.round["marginal_mass"][:, 0][expected] == 0).all()
    assert (ctx.round["marginals"][:, 0][expected] == 0).all()
    assert np.isfinite(cov[~expected]).all()


@pytest.mark.slow
def test_empty_joints_are_never_selected(without_evidence):
    _, ctx, _ = without_evidence
    empty = ~np.isfinite(ctx.round["mean"][:, 0]).all(axis=-1)
    selected = ctx.round["selected"][:, 0]
    assert not selected[empty].any()
    assert selected[~empty].any()


@pytest.mark.slow
def test_empty_frames_and_joints_are_counted(without_evidence):
    _, _, results = without_evidence
    for stage in ("ps", "selection"):
        assert results[stage].figures["empty_frames"] == 9  # frame 5 and frames 8-15
        assert results[stage].figures["empty_joints"] == 9 * 17 + 1


def test_empty_frames_and_joints_are_counted_in_the_report(without_evidence):
    from harvest_tasks.products.report.figures import round_figures

    _, ctx, _ = without_evidence
    figures = round_figures(read_finished_round(ctx.store_uri, "walk"), ctx.session.rig)
    assert figures.empty_frames == 9
    assert figures.empty_joints == 9 * 17 + 1


def test_frames_with_evidence_are_still_harvested(without_evidence):
    synthetic, ctx, _ = without_evidence
    error = np.linalg.norm(ctx.round["mean"][:, 0] - synthetic.joints3d, axis=-1)
    frames = [0, 1, 3, 4, 6, 7]
    assert np.nanmean(error[frames]) < 0.08


@pytest.mark.slow
def test_view_without_evidence_contributes_nothing(finished):
    """A view whose heatmaps are all zero changes no unary: fusing it equals leaving it out."""
    import torch

    from harvest_tasks.fusion.unaries import fusion_cameras
    from harvest_tasks.ps.frame import frame_unaries

    session_path, store = finished
    session = load_session(session_path)
    group = zarr.open_group(str(store / "walk.zarr" / "round-0"), mode="r")
    heatmaps = torch.as_tensor(group["heatmaps"][3]).float()
    rois = torch.as_tensor(group["rois"][3], dtype=torch.float32)
    cube = torch.as_tensor(group["cubes"][3, 0], dtype=torch.float32)
    lengths = torch.as_tensor(group["limb_lengths"][0] / float(cube[3] / CONFIG.fusion.grid_size)).nan_to_num(0.0)
    cameras = fusion_cameras(session.rig, torch.device("cpu"))
    parents = session.skeleton.parents
    blank = heatmaps.clone()
    blank[1] = 0
    with_blank = frame_unaries(blank, rois, cameras, cube, parents, lengths, CONFIG.fusion, CONFIG.ps)
    keep = [0, 2, 3]
    without = frame_unaries(heatmaps[keep], rois[keep], [cameras[c] for c in keep], cube, parents, lengths,
                            CONFIG.fusion, CONFIG.ps)
    assert torch.allclose(with_blank, without, atol=1e-5)


@pytest.mark.slow
def test_frame_whose_evidence_cannot_fit_the_limbs_is_empty_and_the_rest_goes_on(tmp_path):
    synthetic = make_synthetic_session(tmp_path / "walk", num_frames=8, seed=6, heatmap_size=32)
    ctx = context(synthetic.path, tmp_path / "store", CONFIG.model_copy(update={"chunk_frames": 8}))
    ctx.begin_all()
    for stage in ("evidence", "persons", "cubes", "limbs"):
        stages.STAGE_FUNCTIONS[stage](ctx)
    # A 0.2 m cube for frame 3: its thighs (0.45 m) are longer than the cube's diagonal, so no
    # pose has a non-zero posterior there.
    cubes = ctx.round["cubes"][:, 0]
    cubes[3, 3] = 0.2
    ctx.round["cubes"][:, 0] = cubes
    ps = stages.ps_stage(ctx)
    selection = stages.selection_stage(ctx)
    empty = ~np.isfinite(ctx.round["mean"][:, 0]).all(axis=-1)
    assert empty[3].all()
    assert not empty[[0, 1, 2, 4, 5, 6, 7]].any()
    assert ps.figures["empty_frames"] == 1
    assert selection.figures["empty_joints"] == 17
    assert not ctx.round["selected"][3, 0].any()


@pytest.mark.parametrize("how", ["truncated", "random"])
def test_corrupt_input_chunk_is_one_line_naming_it_and_nothing_is_written(tmp_path, how):
    synthetic = make_synthetic_session(tmp_path / "walk", num_frames=NUM_FRAMES, seed=5, heatmap_size=32)
    bad = synthetic.path / "heatmaps.zarr" / "heatmaps" / "c" / "1" / "0" / "0" / "0" / "0"
    corrupt(bad, how)
    named = "array heatmaps: chunk .*heatmaps.zarr/heatmaps/c/1/0/0/0/0 cannot be read"
    with pytest.raises(ChunkError, match=named) as err:
        run_all(synthetic.path, tmp_path / "store")
    assert "\n" not in str(err.value)
    assert files_under(tmp_path / "store") == []


@pytest.mark.slow
def test_corrupt_round_chunk_read_by_a_stage_is_named(finished_copy):
    session_path, store = finished_copy
    bad = chunk_file(store, "heatmaps", 2)
    corrupt(bad, "random")
    ctx = context(session_path, store)
    ctx.round["done/ps"][:] = False  # as if the PS stage had not run: it reads the heatmaps
    with pytest.raises(ChunkError, match=f"array round-0/heatmaps: chunk {bad} cannot be read.*harvest run"):
        stages.ps_stage(ctx)
    # The chunks before it were solved and kept, though the stage reads a chunk ahead.
    assert ctx.round["done/ps"][:].tolist()[:3] == [True, True, False]


@pytest.mark.slow
@pytest.mark.parametrize(("array", "block", "recomputed"), [
    ("mean", 1, {"ps": 1}), ("selected", 2, {"selection": 1}), ("heatmaps", 3, {"evidence": 1}),
    ("cubes", 0, {"cubes": 1}),
])
def test_corrupt_output_chunk_is_recomputed_by_a_rerun(finished, finished_copy, array, block, recomputed):
    session_path, store = finished_copy
    expected = zarr.open_group(str(finished[1] / "walk.zarr" / "round-0"), mode="r")
    instance = open_session(store, "walk", mode="r").attrs["instance"]
    corrupt(chunk_file(store, array, block), "truncated")
    ctx, results = run_all(session_path, store)
    assert {stage: r.chunks_computed for stage, r in results.items()} == {
        stage: recomputed.get(stage, 0) for stage in stages.STAGES}
    for name in ROUND_ARRAYS:
        assert np.array_equal(ctx.round[name][:], expected[name][:], equal_nan=True), name
    assert open_session(store, "walk", mode="r").attrs["instance"] != instance  # caches cannot answer it


@pytest.mark.slow
def test_export_of_a_corrupt_output_chunk_names_it_and_the_repair(finished_copy):
    session_path, store = finished_copy
    bad = chunk_file(store, "cov", 1)
    corrupt(bad, "random")
    with pytest.raises(ChunkError, match=f"array round-0/cov: chunk {bad} cannot be read.*`harvest run`"):
        read_finished_round(store, "walk")
    run_all(session_path, store)
    assert np.isfinite(read_finished_round(store, "walk").cov).all()


@pytest.mark.slow
def test_corrupt_done_marker_counts_as_not_done(finished_copy):
    session_path, store = finished_copy
    corrupt(store / "walk.zarr" / "round-0" / "done" / "ps" / "c" / "2", "random")
    _, results = run_all(session_path, store)
    assert results["ps"].chunks_computed == 1


@pytest.mark.slow
def test_session_group_cut_short_is_completed_by_the_next_run(finished, tmp_path):
    session_path, _ = finished
    store = tmp_path / "store"
    # A SIGKILL between two attribute writes of an older Harvest: the version only.
    group = zarr.open_group(str(store / "walk.zarr"), mode="w")
    group.update_attributes({"harvest_store_version": STORE_FORMAT_VERSION, "session_id": "walk"})
    ctx, results = run_all(session_path, store)
    attrs = open_session(store, "walk", mode="r").attrs
    assert attrs["camera_names"] == ctx.session.camera_names
    assert attrs["joint_names"] == list(ctx.session.skeleton.joint_names)
    assert "instance" in attrs
    assert results["selection"].chunks_computed == 1


@pytest.mark.slow
def test_partial_attributes_with_finished_chunks_are_refused(finished_copy):
    session_path, store = finished_copy
    group = zarr.open_group(str(store / "walk.zarr"), mode="a")
    group.attrs.put({"harvest_store_version": STORE_FORMAT_VERSION, "session_id": "walk"})
    with pytest.raises(StoreError, match="lacks the attributes"):
        run_all(session_path, store)


def _nan_heatmap(heatmaps, rois):
    heatmaps[9, 2, 5, 3, 3] = np.nan


def _negative_heatmap(heatmaps, rois):
    heatmaps[9, 2, 5, 3, 3] = -1


def _singular_roi(heatmaps, rois):
    rois[9, 2, :, :2] = [[1.0, 2.0], [2.0, 4.0]]


def _infinite_roi(heatmaps, rois):
    rois[9, 2, 0, 2] = np.inf


def _roi_of_smaller_heatmaps(heatmaps, rois):
    rois[9, 2] /= 8  # made for 4x4 heatmaps: the 32x32 ones' peaks land far outside the image


@pytest.mark.slow
@pytest.mark.parametrize(("edit", "message"), [
    (_nan_heatmap, "heatmaps of frame 9, camera {camera}, joint left_shoulder have NaN, infinite or negative"),
    (_negative_heatmap, "heatmaps of frame 9, camera {camera}, joint left_shoulder have NaN, infinite or negative"),
    (_singular_roi, "ROI of frame 9, camera {camera} is singular"),
    (_infinite_roi, "ROI of frame 9, camera {camera} has NaN or infinite values"),
    (_roi_of_smaller_heatmaps, "heatmaps of frame 9, camera {camera}: the 32x32 heatmaps and their ROI disagree"),
])
def test_bad_heatmaps_or_rois_write_nothing_and_the_corrected_rerun_succeeds(tmp_path, edit, message):
    synthetic = make_synthetic_session(tmp_path / "walk", num_frames=NUM_FRAMES, seed=5, heatmap_size=32)
    clean = zarr.open_group(str(synthetic.path / "heatmaps.zarr"), mode="r")
    clean_heatmaps, clean_rois = clean["heatmaps"][:], clean["rois"][:]
    rewrite_heatmaps(synthetic.path, edit)
    store = tmp_path / "store"
    store.mkdir()
    with pytest.raises(HeatmapError, match=message.format(camera=synthetic.camera_names[2])):
        run_all(synthetic.path, store)
    assert files_under(store) == []

    def restore(heatmaps, rois):
        heatmaps[:], rois[:] = clean_heatmaps, clean_rois

    rewrite_heatmaps(synthetic.path, restore)
    _, results = run_all(synthetic.path, store)
    assert results["selection"].chunks_computed == 1


def test_one_pixel_heatmaps_are_refused_before_anything_is_written(tmp_path):
    synthetic = make_synthetic_session(tmp_path / "walk", num_frames=4, seed=5, heatmap_size=1)
    with pytest.raises(HeatmapError, match="heatmaps are 1x1 pixels"):
        run_all(synthetic.path, tmp_path / "store")
    assert files_under(tmp_path / "store") == []


@pytest.mark.slow
def test_arrays_of_a_failed_first_run_are_recreated_for_the_corrected_one(tmp_path):
    synthetic = make_synthetic_session(tmp_path / "walk", num_frames=8, seed=5, heatmap_size=16)
    store = tmp_path / "store"
    context(synthetic.path, store).begin_all()  # arrays for 16-pixel heatmaps, no chunk done
    make_synthetic_session(tmp_path / "walk", num_frames=8, seed=5, heatmap_size=32)
    ctx, results = run_all(synthetic.path, store)
    assert ctx.round["heatmaps"].shape[-2:] == (32, 32)
    assert results["evidence"].chunks_computed == 2
