"""Benchmarks (not tests): each `bench_*` module measures one thing and prints one JSON object, from
its own `python bench/<module>.py` or, for the registered ones, `harvest bench NAME [--json]`.

The Shelf benchmark's inputs live here too, not in `harvest_tasks`, since only it reads them: the
Shelf distribution's reader (`shelf_data`), OpenPose's part-affinity grouping of its candidates
(`paf_grouping`) and its PCP scoring (`shelf_scoring`)."""

from __future__ import annotations

import importlib

# name -> (module, function returning one JSON-serialisable dict)
BENCHMARKS = {
    "ps": ("bench.bench_ps", "bench_ps"),
    "pipeline": ("bench.bench_pipeline", "bench_pipeline"),
    "single-view": ("bench.bench_single_view", "bench_single_view"),
    "throughput": ("bench.bench_throughput", "bench_throughput"),
    "shelf": ("bench.bench_shelf", "bench_shelf"),
    "multiperson": ("bench.bench_multiperson", "bench_multiperson"),
    "association": ("bench.bench_association", "bench_association"),
    "scale": ("bench.bench_scale", "bench_scale"),
    "trial": ("bench.bench_trial", "bench_trial"),
}


def run_benchmark(name: str, **options) -> dict:
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r} ({', '.join(BENCHMARKS)})")
    module, function = BENCHMARKS[name]
    return getattr(importlib.import_module(module), function)(**options)
