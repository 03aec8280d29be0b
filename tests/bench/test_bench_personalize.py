"""bench_personalize's held-out comparison of round 0 and round 1: per scope (every person, each
person by track id), the change of LOCO, limb stability and camera agreement, and its table."""

from __future__ import annotations

from bench.bench_personalize import change_pct, compare_figures, heldout_comparison, markdown_table


def _figures(loco, limbs, agreement, persons=()):
    return {"loco_median_px": loco, "limb_stability_pct_median": limbs, "camera_agreement_median_px": agreement,
            "loco_median_px_per_joint": {"nose": loco, "left_eye": None},
            "limb_stability_pct": {"nose-left_eye": limbs}, "persons": list(persons)}


def test_change_is_relative_to_round_zero_and_missing_where_a_figure_is():
    assert change_pct(20.0, 15.0) == -25.0
    assert change_pct(None, 15.0) is None and change_pct(0.0, 1.0) is None and change_pct(2.0, None) is None
    compared = compare_figures(_figures(20.0, 4.0, 8.0), _figures(15.0, 5.0, None))
    assert compared["loco_median_px"] == {"round0": 20.0, "round1": 15.0, "change_pct": -25.0}
    assert compared["limb_stability_pct_median"]["change_pct"] == 25.0
    assert compared["camera_agreement_median_px"]["change_pct"] is None
    assert compared["loco_median_px_per_joint_change_pct"] == {"nose": -25.0, "left_eye": None}
    assert compared["limb_stability_pct_change_pct"] == {"nose-left_eye": 25.0}


def test_persons_are_matched_by_track_id_and_the_target_is_ten_percent_less_loco():
    round0 = _figures(20.0, 4.0, 8.0, [{"person": 7, **_figures(10.0, 1.0, 2.0)}, {"person": 9, **_figures(30.0, 1.0, 2.0)}])
    round1 = _figures(18.5, 4.0, 8.0, [{"person": 9, **_figures(15.0, 1.0, 2.0)}, {"person": 3, **_figures(1.0, 1.0, 1.0)}])
    comparison = heldout_comparison(round0, round1)
    assert list(comparison["persons"]) == ["9"]  # 7 lost, 3 new: no pair
    assert comparison["persons"]["9"]["loco_median_px"]["change_pct"] == -50.0
    assert comparison["loco_target_met"] is False  # -7.5 %
    assert heldout_comparison(round0, _figures(18.0, 4.0, 8.0))["loco_target_met"] is True
    table = markdown_table({"ps-sel": comparison}).splitlines()
    assert table[0].startswith("| arm | who | LOCO median px")
    assert table[2] == "| ps-sel | all | 20.00 -> 18.50 (-7.5 %) | 4.00 -> 4.00 (+0.0 %) | 8.00 -> 8.00 (+0.0 %) |"
    assert table[3].startswith("| ps-sel | person 9 | 30.00 -> 15.00 (-50.0 %)")
