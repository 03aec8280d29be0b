"""bench/bench_models.py's pure parts: the rows it builds from `harvest evaluate`'s figures, and the
comparison rule by which a default model is chosen (no harvest, nothing timed)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.bench_models import (
    compare,
    config_toml,
    evaluation_path,
    ms_per_crop,
    row_from_evaluation,
    store_name,
)
from storage_schemas.configs import load_config


def _evaluation(session_id="demo-single-person", reprojection=13.851, loco=21.49, limbs=1.25, persons=()):
    return {
        "session_id": session_id, "round_index": 0, "frame_start": 0, "num_frames": 100, "num_cameras": 4,
        "num_joints": 17, "selected_fraction": 0.8123, "reprojection_px": reprojection,
        "reprojection_px_selected": 13.65, "limb_stability_pct_median": limbs,
        "limb_stability_pct": {"a-b": 1.0, "b-c": 2.5, "c-d": None},
        "loco": {"median_px": loco, "cameras": [{"camera": "cam01", "median_px": 20.0},
                                                {"camera": "cam02", "median_px": None}]},
        "persons": list(persons),
    }


def test_config_names_the_model_and_is_a_valid_pipeline_config(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(config_toml("blazepose-heavy"))
    config = load_config(path)
    assert config.heatmaps.model == "blazepose-heavy"
    assert config.model_copy(update={"heatmaps": config.heatmaps.model_copy(update={"model": "blazepose-full"})}) \
        == type(config)()  # nothing else differs from the default


def test_store_names_are_path_safe_and_distinct():
    assert store_name("demo-single-person", "blazepose-heavy") == "demo-single-person-blazepose-heavy"
    odd = store_name("s", "torch:pkg.mod:Net@/ckpts/a b.pt")
    assert "/" not in odd and ":" not in odd and " " not in odd
    assert store_name("s", "blazepose-lite") != store_name("s", "blazepose-full")


def test_single_person_row_holds_the_round_figures_and_no_person_list():
    row = row_from_evaluation(_evaluation(persons=[{"person": 0, "frames_present": 100}]), "blazepose-full")
    assert row["session"] == "demo-single-person" and row["model"] == "blazepose-full"
    assert row["reprojection_px"] == 13.851 and row["loco_px"] == 21.49 and row["limb_stability_pct"] == 1.25
    assert row["selected_pct"] == 81.23
    assert row["loco_px_per_camera"] == {"cam01": 20.0, "cam02": None}
    assert row["limb_stability_pct_mean"] == 1.75  # over the limbs with a figure
    assert row["limb_stability_pct_per_limb"] == {"a-b": 1.0, "b-c": 2.5, "c-d": None}
    assert "persons" not in row


def test_multi_person_row_lists_each_persons_figures():
    persons = [
        {"person": 0, "frames_present": 100, "reprojection_px": 13.4, "loco_median_px": 20.1,
         "limb_stability_pct_median": 2.0},
        {"person": 2, "frames_present": 97, "reprojection_px": 3.6, "loco_median_px": None,
         "limb_stability_pct_median": 1.5},
    ]
    row = row_from_evaluation(_evaluation("demo-multi-person", persons=persons), "blazepose-heavy")
    assert [p["person"] for p in row["persons"]] == [0, 2]
    assert row["persons"][1] == {"person": 2, "frames_present": 97, "reprojection_px": 3.6, "loco_px": None,
                                 "limb_stability_pct": 1.5}


def test_missing_loco_gives_none():
    evaluation = _evaluation() | {"loco": None}
    row = row_from_evaluation(evaluation, "m")
    assert row["loco_px"] is None and row["loco_px_per_camera"] == {}


def test_ms_per_crop():
    assert ms_per_crop({"model_s": 7.92, "crops": 400}) == 19.8
    assert ms_per_crop({"model_s": 0.0, "crops": 0}) is None


def test_evaluation_path_is_read_from_the_last_line():
    out = ("evaluation of x round 0: ...\n  reprojection error (median): 13.85 px\n"
           "evaluation: /s/x.report/round-0/evaluation.json\n")
    assert evaluation_path(out) == Path("/s/x.report/round-0/evaluation.json")
    with pytest.raises(ValueError):
        evaluation_path("nothing here\n")


def test_compare_needs_lower_errors_and_limbs_not_worse():
    rows = [
        row_from_evaluation(_evaluation("a", 14.0, 21.0, 1.2), "full"),
        row_from_evaluation(_evaluation("a", 13.0, 20.0, 1.2), "heavy"),
        row_from_evaluation(_evaluation("b", 14.0, 21.0, 1.2), "full"),
        row_from_evaluation(_evaluation("b", 13.0, 20.0, 1.5), "heavy"),  # limbs worse
        row_from_evaluation(_evaluation("c", 14.0, 21.0, 1.2), "full"),  # no heavy row
    ]
    result = compare(rows, "heavy", "full")
    assert set(result) == {"a", "b"}
    assert result["a"]["better"] and result["a"]["delta"] == {"reprojection_px": -1.0, "loco_px": -1.0,
                                                              "limb_stability_pct": 0.0}
    assert not result["b"]["better"]
    assert compare(rows, "heavy", "full", limb_tolerance_pct=0.5)["b"]["better"]
    assert not compare(rows, "full", "heavy")["a"]["better"]
