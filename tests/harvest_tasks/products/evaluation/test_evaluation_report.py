"""Leave-one-camera-out, evaluate_round and its files, comparisons, and `harvest evaluate`."""

import json

import numpy as np
import pytest
import torch

from flows.cli import main
from harvest_tasks import stages
from harvest_tasks.products.evaluation import (
    EvaluationResult,
    compare_rounds,
    evaluate_round,
    leave_one_camera_out,
    load_evaluation,
    loco_means,
)
from harvest_tasks.products.report import default_report_dir
from harvest_tasks.session.loading import load_session
from harvest_tasks.store.errors import StoreError
from harvest_tasks.products.rounds import read_finished_round
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig

NUM_FRAMES = 8


@pytest.fixture(scope="module")
def harvested(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("evaluate")
    synthetic = make_synthetic_session(root / "walk", num_frames=NUM_FRAMES, seed=0)
    session = load_session(synthetic.path)
    ctx = stages.HarvestContext(session, str(root / "store"), PipelineConfig(chunk_frames=NUM_FRAMES))
    for name in stages.STAGES:
        getattr(stages, f"{name}_stage")(ctx)
    unfinished = stages.HarvestContext(session, str(root / "unfinished"), PipelineConfig(chunk_frames=NUM_FRAMES))
    for name in ("evidence", "persons", "cubes"):
        getattr(stages, f"{name}_stage")(unfinished)
    return {"session": session, "path": synthetic.path, "store": str(root / "store"),
            "unfinished": str(root / "unfinished"), "truth": synthetic.joints3d}


@pytest.fixture(scope="module")
def loco(harvested):
    data = read_finished_round(harvested["store"], "walk")
    return data, leave_one_camera_out(data, harvested["session"].rig, max_frames=4)


@pytest.mark.slow
def test_loco_every_camera_small_error(harvested, loco):
    data, result = loco
    rig = harvested["session"].rig
    assert [c.camera for c in result.cameras] == rig.names
    assert result.frames == [0, 2, 5, 7]
    # the floor: the true joints projected into each view against that view's own (noisy) peaks
    truth = np.moveaxis(rig.project(harvested["truth"]), 0, 1)  # (F, C, J, 2)
    floor = np.median(np.linalg.norm(truth - data.peaks[..., :2], axis=-1))
    for camera in result.cameras:
        assert camera.count > 0.9 * len(result.frames) * data.num_joints
        assert camera.median_px < 2.5 * floor, (camera, floor)
        assert camera.median_px < 20.0  # 1920x1080 views, ~8 px per heatmap cell
        assert camera.in_sample_px is not None
        assert camera.in_sample_px <= camera.median_px + 1.0
    assert result.median_px < 2 * floor


@pytest.mark.slow
def test_loco_is_a_harvest_without_the_camera(harvested, loco):
    data, _ = loco
    # held-out means are close to the ground truth (3 views left)
    means = loco_means(data, harvested["session"].rig, "cam02", [1, 6])
    errors = np.linalg.norm(means - harvested["truth"][[1, 6]], axis=-1)
    assert np.median(errors) < 0.06


@pytest.mark.slow
def test_evaluate_round_writes_json_markdown_png(harvested):
    result = evaluate_round(harvested["store"], harvested["session"], max_loco_frames=2)
    folder = default_report_dir(harvested["store"], "walk", 0)
    assert result.files == {name: f"{folder}/{name}" for name in ("evaluation.json", "evaluation.md", "evaluation.png")}
    loaded = load_evaluation(result.files["evaluation.json"])
    assert loaded == result
    g = result.groundtruth
    assert g is not None
    assert 0 < g.mpjpe_selected < 0.05
    assert 0 < g.mpjpe_all < 0.06  # metres, synthetic subject
    assert g.pa_mpjpe_all <= g.mpjpe_all + 1e-9
    assert g.pcp > 0.9
    assert set(g.pcp_limbs) <= set(g.pcp_per_limb)
    assert set(g.mpjpe_per_joint) == set(harvested["session"].skeleton.joint_names)
    assert result.loco is not None
    assert len(result.loco.cameras) == 4
    assert result.reprojection_px is not None
    assert result.limb_stability_pct_median is not None
    def leaves(value):
        if isinstance(value, dict):
            return [v for item in value.values() for v in leaves(item)]
        if isinstance(value, list):
            return [v for item in value for v in leaves(item)]
        return [value]

    numbers = [v for v in leaves(json.loads(open(result.files["evaluation.json"]).read())) if not isinstance(v, str)]
    assert all(v is None or type(v) in (int, float, bool) for v in numbers)
    assert len(numbers) > 100
    assert open(result.files["evaluation.png"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    text = open(result.files["evaluation.md"]).read()
    assert text == result.markdown()
    assert "MPJPE" in text
    assert "| cam01 |" in text


@pytest.mark.slow
def test_compare_rounds_table_and_plot(harvested, tmp_path):
    base = evaluate_round(harvested["store"], harvested["session"], loco=False, write=False)
    better = base.model_copy(update={"groundtruth": base.groundtruth.model_copy(update={"mpjpe_selected": 0.001}),
                                     "reprojection_px": 1.0})
    comparison = compare_rounds({"generic": base, "fine-tuned": better}, out=tmp_path / "cmp")
    assert comparison.labels == ["generic", "fine-tuned"]
    assert comparison.table["MPJPE selected"]["fine-tuned"] == 0.001
    assert "LOCO px" not in comparison.table  # no arm has it
    assert "| MPJPE selected |" in comparison.markdown
    assert "**0.001**" in comparison.markdown
    assert (tmp_path / "cmp" / "comparison.png").read_bytes()[:4] == b"\x89PNG"
    saved = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    assert EvaluationResult.model_validate(saved["evaluations"]["generic"]) == base


def test_unfinished_round_one_line_error_nothing_written(harvested, tmp_path):
    with pytest.raises(StoreError, match="stage ps has not finished"):
        evaluate_round(harvested["unfinished"], harvested["session"], out=tmp_path / "report")
    assert not (tmp_path / "report").exists()


@pytest.mark.slow
def test_cli_evaluate(harvested, tmp_path, capfd):
    code = main(["evaluate", str(harvested["path"]), "--store", harvested["store"], "--out", str(tmp_path / "ev")])
    out, err = capfd.readouterr()
    assert code == 0, err
    assert "leave-one-camera-out error" in out
    assert "MPJPE" in out
    assert "reprojection error" in out
    result = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert result["session_id"] == "walk"
    assert len(result["loco"]["cameras"]) == 4
    assert result["loco"]["frames"] == list(range(NUM_FRAMES))

    report = default_report_dir(harvested["unfinished"], "walk", 0)
    code = main(["evaluate", str(harvested["path"]), "--store", harvested["unfinished"]])
    out, err = capfd.readouterr()
    assert code == 2
    assert err.strip().startswith("harvest: error:")
    assert len(err.strip().splitlines()) == 1
    assert "stage ps has not finished" in err
    import os

    assert not os.path.exists(report)

    code = main(["evaluate", "walk", "--store", harvested["store"]])
    out, err = capfd.readouterr()
    assert code == 2
    assert "needs the session directory" in err
