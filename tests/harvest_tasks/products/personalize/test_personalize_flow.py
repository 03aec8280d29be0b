"""The personalisation flow and CLI wiring: round k's model spec feeds round k+1's harvest, and bad
input reaches the user as one line (exit status 2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tests.conftest import FAST_PERSONALIZE

from harvest_tasks.heatmaps.models.hourglass import StackedHourglass
from harvest_tasks.store.layout import round_group
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")


def fake_harvest(calls, group):
    def harvest(session_path, store_uri, config=None, frames=None, round_index=0, report=True):
        calls.append((round_index, config.heatmaps.model))
        if round_index > 0:  # round k+1 "harvested" by the new model: round k's arrays, its model recorded
            source, target = group[f"round-{round_index - 1}"], round_group(group, round_index)
            for name in ("mean", "cov", "selected", "selection_weight", "rois", "peaks", "done/ps", "done/selection"):
                target.create_array(name, data=np.asarray(source[name][:]), overwrite=True)
            target.attrs.update({**dict(source.attrs), "heatmap_model": config.heatmaps.model, "heatmap_weights_sha256": None})
        return []
    return harvest


@pytest.mark.slow
def test_flow_harvests_each_round_with_the_previous_rounds_model(tiny_round, monkeypatch, prefect_harness):
    import flows.personalize as module
    from harvest_tasks.products.personalize import PersonalizeConfig
    from storage_schemas.configs import PipelineConfig

    session, store, group = tiny_round
    root = session.root
    calls = []
    monkeypatch.setattr(module, "harvest_session", fake_harvest(calls, group))
    summaries = module.personalize([str(root)], store, rounds=2, arm="ps-sel",
                                   config=PipelineConfig(heatmaps={"model": "hourglass"}),
                                   pconfig=PersonalizeConfig(**FAST_PERSONALIZE), evaluate=False)
    (summary,) = summaries
    first, second = summary["models"]
    assert [c[0] for c in calls] == [0, 1, 2]
    assert calls[0][1] == "hourglass"
    assert calls[1][1] == first["model_spec"]
    assert calls[2][1] == second["model_spec"]
    assert f"round-1-{first['weights_sha256'][:16]}.pt" in first["model_spec"]
    assert f"round-2-{second['weights_sha256'][:16]}.pt" in second["model_spec"]
    assert second["base_model"] == first["model_spec"]
    with pytest.raises(ValueError, match="unknown personalisation arm 'best'"):
        module.personalize([str(root)], store, arm="best")


def run_cli(capfd, *argv):
    from flows.cli import main

    code = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return code, out, err


@pytest.mark.slow
def test_cli_reports_a_checkpoint_of_another_architecture_in_one_line(tiny_round, tmp_path, capfd, monkeypatch):
    import flows.personalize as module

    session, store, group = tiny_round
    root = session.root
    wrong = tmp_path / "hourglass.pt"
    torch.save(StackedHourglass(channels=32).state_dict(), wrong)
    group["round-0"].attrs["heatmap_model"] = f"hourglass@{wrong}"
    monkeypatch.setattr(module, "harvest_session", fake_harvest([], group))
    code, _, err = run_cli(capfd, "personalize", root, "--store", store, "--no-loco")
    lines = [line for line in err.splitlines() if line.startswith("harvest: error")]
    assert code == 2, err
    assert len(lines) == 1, err
    assert "does not fit hourglass" in lines[0], err


@pytest.mark.slow
def test_cli_refuses_a_session_without_video(tmp_path, capfd):
    synthetic = make_synthetic_session(tmp_path / "synthetic", num_frames=4)
    code, _, err = run_cli(capfd, "personalize", synthetic.path, "--store", tmp_path / "store")
    assert code == 2
    assert "brings its own heatmaps" in err
    assert "needs videos" in err
    assert not (tmp_path / "store").exists()
    code, _, err = run_cli(capfd, "train3d", synthetic.path, "--store", tmp_path / "store")
    assert code == 2
    assert "harvest: error:" in err
