"""Loading ahead what a run is about to need, in a background thread, while the run waits for
something else.

`harvest run` waits 2-3 s for its temporary Prefect server to answer (the server imports itself
in another process, on the other core). That time is idle in the command's own process, so the
PS stage's worker processes start, the stage modules are imported (torch with them: 1.5-2 s that
the first task paid otherwise, whatever the session's kind of evidence), the 2D model and the
person detector are loaded and run once on blank input (the first pass through a network also
prepares its kernels), and the report's plotting library draws one tiny figure (imports, 3D
axes, fonts). The models are the process-wide shared ones
(`shared_models.inference_model`, `shared_models.load_detector`): the evidence stage then finds
them ready, or waits on their loading lock.

Nothing here may fail a run: an error (a missing download, a broken checkpoint) is left for the
stage itself to meet and report.
"""

from __future__ import annotations

import threading

from storage_schemas.configs import PipelineConfig


def warm_up(session, config: PipelineConfig, ps_here: bool = True) -> threading.Thread:
    """Start loading what harvesting `session` with `config` will need; the started (daemon) thread.
    `ps_here`: whether the PS stage runs in this process (the threads runner), whose workers then
    start too; under Dask they would only take a core and 0.3 GB from the Dask workers' start."""
    thread = threading.Thread(target=_warm_up, args=(session, config, ps_here), name="harvest-warm-up", daemon=True)
    thread.start()
    return thread


def _warm_up(session, config: PipelineConfig, ps_here: bool) -> None:
    try:
        # The workers first: they import torch in processes of their own, on a core that this
        # process's start-up (held to one core by the GIL) leaves idle; started after the models,
        # they took that core from the evidence stage instead.
        if ps_here:
            _start_ps_workers()
        _warm_up_stages()
        if session.inputs == "video":  # the first stage runs the 2D model on the videos
            _warm_up_models(config.heatmaps.model)
        _warm_up_plots()
    except Exception:  # noqa: BLE001 - the stage reports it, with its context
        return


def _warm_up_stages() -> None:
    from harvest_tasks.stages import stage_functions

    stage_functions()


def _warm_up_plots() -> None:
    """A tiny 3D figure with text, to PNG: imports Matplotlib's Agg canvas and 3D axes and loads
    its fonts, as the report's pictures then need them."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(1, 1))
    FigureCanvasAgg(figure)
    figure.add_subplot(projection="3d").set_title("warm-up")
    figure.savefig(io.BytesIO(), format="png", dpi=20)


def _start_ps_workers() -> None:
    """The worker processes the PS stage will solve with (harvest_tasks/solve_pool.py), started now:
    each imports torch on its own (about 2 s of a core) while the run starts and the evidence
    stage runs, instead of while the PS waits for it."""
    from harvest_tasks.device import default_device
    from harvest_tasks.solve_pool import workers_for, start_workers
    from harvest_tasks.threads import harvests_running, threads_per_task

    start_workers(workers_for(default_device(), threads_per_task(1, processes=harvests_running())))


def _warm_up_models(model_id: str) -> None:
    import numpy as np
    import torch

    from harvest_tasks.device import default_device
    from harvest_tasks.heatmaps.heatmap_model import CPU_PASS_CROPS
    from harvest_tasks.heatmaps.shared_models import inference_model, load_detector

    model = inference_model(model_id, default_device())
    model.heatmaps(torch.zeros(CPU_PASS_CROPS, 3, model.input_size, model.input_size))
    load_detector(str(model.device)).detect(np.zeros((256, 256, 3), np.uint8))
