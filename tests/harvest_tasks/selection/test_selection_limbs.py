import numpy as np
import pytest

from harvest_tasks.ps.limbs import estimate_limb_lengths, limb_distances
from harvest_tasks.selection.rules import covariance_uncertainty, select, select_most_confident


def test_select_most_confident_per_joint():
    rng = np.random.default_rng(0)
    uncertainty = rng.random((20, 3))
    selected = select_most_confident(uncertainty, 0.7)
    assert (selected.sum(axis=0) == 14).all()
    for j in range(3):
        assert uncertainty[selected[:, j], j].max() < uncertainty[~selected[:, j], j].min()


def test_selection_skips_invalid_and_rejects_bad_fraction():
    uncertainty = np.array([[1.0], [np.nan], [0.5], [2.0]])
    selected = select_most_confident(uncertainty, 0.5)
    assert selected[:, 0].tolist() == [True, False, True, False]
    with pytest.raises(ValueError, match="fraction"):
        select_most_confident(uncertainty, 0.0)


def test_covariance_rule_uses_determinant():
    covariance = np.stack([np.eye(3) * s for s in (1.0, 0.1, 3.0, 0.5)])[:, None]
    assert np.allclose(covariance_uncertainty(covariance)[:, 0], [1.0, 1e-3, 27.0, 0.125])
    selected = select("covariance_det", 0.5, covariance=covariance)
    assert selected[:, 0].tolist() == [False, True, False, True]
    hm = select("heatmap_max", 0.25, heatmap_scores=np.array([[0.1], [0.9], [0.5], [0.3]]))
    assert hm[:, 0].tolist() == [False, True, False, False]


def test_limb_lengths_robust_to_outlier_frames():
    parents = (-1, 0, 1)
    rng = np.random.default_rng(1)
    frames = 30
    points = np.zeros((frames, 3, 3))
    directions = rng.normal(size=(frames, 2, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    points[:, 1] = points[:, 0] + 0.4 * directions[:, 0]
    points[:, 2] = points[:, 1] + 0.3 * directions[:, 1]
    confident = np.ones((frames, 3), bool)
    points[:4, 2] += 2.0  # gross outliers in a few frames
    lengths, counts = estimate_limb_lengths(points, confident, parents, ("a", "b", "c"))
    assert np.isnan(lengths[0])
    assert lengths[1] == pytest.approx(0.4)
    assert abs(lengths[2] - 0.3) < 0.01
    assert counts[1] == frames
    assert np.allclose(limb_distances(points, parents)[10:, 1], 0.4)


def test_limb_lengths_error_names_limb():
    points = np.full((3, 2, 3), np.nan)
    with pytest.raises(ValueError, match="a-b"):
        estimate_limb_lengths(points, np.ones((3, 2), bool), (-1, 0), ("a", "b"))


@pytest.mark.slow
@pytest.mark.parametrize("refine_frames", [3, 5])
def test_limb_refinement_solves_refine_frames_evenly_spaced_frames(tmp_path, monkeypatch, refine_frames):
    from harvest_tasks import stages
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.evidence import person_frames
    from harvest_tasks.synthetic.scenes import make_synthetic_session
    from storage_schemas.configs import PipelineConfig

    session = make_synthetic_session(tmp_path / "walk", num_frames=12, seed=2, heatmap_size=32).path
    config = PipelineConfig(chunk_frames=4, fusion={"grid_size": 32}, limbs={"refine_frames": refine_frames})
    ctx = stages.HarvestContext(load_session(session), str(tmp_path / "store"), config)
    ctx.begin_all()
    solved = []

    def counting(ctx, frames, *args):
        solved.extend(int(f) for f in frames)
        return harvest_person_frames(ctx, frames, *args)

    harvest_person_frames = person_frames.harvest_person_frames
    monkeypatch.setattr(person_frames, "harvest_person_frames", counting)
    for stage in ("evidence", "persons", "cubes", "limbs"):
        stages.STAGE_FUNCTIONS[stage](ctx)
    assert solved == np.linspace(0, 11, refine_frames).round().astype(int).tolist()
    limbs = np.array(ctx.session.skeleton.parents) >= 0
    assert np.isfinite(ctx.round["limb_lengths"][0][limbs]).all()
