"""Stage `ps`: unaries and exact pictorial-structures inference for every person in every frame
it is present in, each from its own views alone (its round's evidence adapter's `own_views`),
so no other person's joints can pull its PS; marginal windows, means and covariances to the store."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from harvest_tasks.device import default_device
from harvest_tasks.evidence.person_frames import read_person_frames, solve_person_frames
from harvest_tasks.solve_pool import workers_for
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.done import mark_done
from harvest_tasks.store.reads import read_array


def ps_stage(ctx: HarvestContext, chunks: list[int] | None = None) -> StageResult:
    """Unaries and exact PS for every person present in every frame; marginal windows, means and
    covariances to the store (NaN and zero where a person is absent).

    A frame with no possible pose, or a joint without evidence, is stored empty (NaN mean and
    covariance, zero marginal) and the rest go on; figures: the empty frames (a present person's
    frame without any joint) and joints found.
    """
    started = time.perf_counter()
    key, todo = ctx.begin("ps", ctx.plan.num_chunks, chunks)
    arrays = ctx.outputs("ps")
    limb_lengths = read_array(ctx.round["limb_lengths"])
    device = default_device()
    # The cores this task may use go to worker processes at one thread each (harvest_tasks/solve_pool.py).
    workers = workers_for(device)
    empty_frames = empty_joints = 0

    def read(chunk: int):
        local = ctx.plan.chunk(chunk)
        return read_person_frames(ctx, np.arange(local.start, local.stop))

    ctx.progress("ps", 0, len(todo))  # the bar starts with the stage, not at its first chunk
    # The next chunk's inputs are read (and decompressed) while this one is solved: read between
    # chunks, they left the workers idle for about a tenth of the stage.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="harvest-ps-read") as reader:
        upcoming = reader.submit(read, todo[0]) if todo else None
        for n, chunk in enumerate(todo):
            inputs = upcoming.result()
            upcoming = reader.submit(read, todo[n + 1]) if n + 1 < len(todo) else None
            local = ctx.plan.chunk(chunk)
            out = {name: np.full((local.stop - local.start, *array.shape[1:]), array.fill_value, array.dtype)
                   for name, array in arrays.items()}
            for f, person, frame in solve_person_frames(ctx, inputs, limb_lengths, device, workers):
                i = (f - local.start, person)
                out["marginals"][i], out["marginal_origin"][i] = frame.window, frame.window_origin
                out["marginal_mass"][i], out["mean"][i], out["cov"][i] = frame.window_mass, frame.mean, frame.covariance
                empty_joints += int(frame.empty.sum())
                empty_frames += int(frame.empty.all())
            for name, values in out.items():
                arrays[name][local] = values
            mark_done(ctx.round, "ps", ctx.plan.num_chunks, chunk)
            ctx.progress("ps", n + 1, len(todo))
    return ctx.result("ps", key, ctx.plan.num_chunks, len(todo), started, empty_frames=float(empty_frames),
                      empty_joints=float(empty_joints))
