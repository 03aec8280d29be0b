"""bench_single_view as `harvest bench single-view` calls it (no progress given): the round-0 harvest
and the training get a progress callable, and the figures are put together (stand-ins for the
demo, the harvest and the training)."""

from __future__ import annotations

from types import SimpleNamespace

from bench import bench_single_view


def test_without_a_progress_the_harvest_and_training_report_to_the_log(monkeypatch, tmp_path):
    import harvest_tasks.products.single_view as single_view
    import harvest_tasks.session.demo as demo
    import harvest_tasks.session.loading as loading
    from harvest_tasks import stages

    given = {}

    def no_round(store, session_id):
        raise ValueError("no round")

    def context(session, store, config, round_index, progress):
        given["harvest"] = progress
        return SimpleNamespace()

    figures = {"xy_px_mean": 9.0, "xy_px_median": 8.0, "z_abs_mean": 0.05, "z_abs_median": 0.04, "views": 160}

    def train3d(roots, store, out, config, round_index, device, progress):
        given["train"] = progress
        progress("train3d", 1, 1)
        return {"heldout": figures, "heldout_mean_pose": {k: 2 * v for k, v in figures.items()},
                "train": {"views": 240, "epoch_losses": [1.0], "seconds": 0.1}, "train_fit": figures}

    monkeypatch.setattr(demo, "build_demo_session", lambda root: tmp_path)
    monkeypatch.setattr(loading, "load_session", lambda root: SimpleNamespace(session_id="demo", root=tmp_path))
    monkeypatch.setattr(single_view, "latest_round", no_round)
    monkeypatch.setattr(single_view, "train3d", train3d)
    monkeypatch.setattr(stages, "HarvestContext", context)
    monkeypatch.setattr(stages, "run_all_stages", lambda ctx: [])
    result = bench_single_view.bench_single_view(workdir=tmp_path)
    assert given["harvest"] is bench_single_view.log_progress and given["train"] is bench_single_view.log_progress
    assert result["heldout_over_mean_pose"] == {"xy_px_mean": 0.5, "xy_px_median": 0.5, "z_abs_mean": 0.5,
                                                "z_abs_median": 0.5}
    assert result["round"] == 0 and result["train_views"] == 240
