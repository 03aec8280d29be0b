"""`harvest personalize`, `harvest train3d` and `harvest predict3d`: the models trained on a
harvest, and what they print."""

from __future__ import annotations

import argparse
import json

from flows.commands.products import check_out
from storage_schemas.errors import HarvestError


def cmd_personalize(args: argparse.Namespace) -> int:
    from flows.display import prefect_console, stage_progress
    from flows.prefect_api import early_server, prefect_api
    from flows.progress import reporting_to
    from harvest_tasks.products.personalize import PersonalizeConfig
    from storage_schemas.configs import load_config

    with early_server() as server:
        config = load_config(args.config)
        pconfig = config_from_options(PersonalizeConfig, arm=args.arm, epochs=args.epochs)
        with prefect_api(server):
            from flows.personalize import personalize  # once the API is set (see _run_session in run.py)

            with prefect_console(args.verbose), stage_progress() as progress, reporting_to(progress):
                summaries = personalize([str(s) for s in args.sessions], args.store, args.rounds, args.arm, config,
                                        pconfig, loco=not args.no_loco)
    for summary in summaries:
        for model in summary["models"]:
            print(f"{summary['session_id']} round {model['round_index']}: {model['model_spec']}"
                  f"{' (reused)' if model['reused'] else ''}")
        print("\n".join(heldout_lines(summary["session_id"], summary["evaluation"])))
    return 0


def heldout_lines(session_id: str, evaluation: list[dict]) -> list[str]:
    """What `harvest personalize` prints of each round's held-out figures (`heldout_figures`):
    a line per round (and per person where there are several) of medians, then each joint's
    leave-one-camera-out error from the first round to the last."""
    lines = []
    for figures in evaluation:
        lines.append(f"{session_id} round {figures['round']} held-out frames: {_error_medians(figures)}")
        if len(figures.get("persons", [])) > 1:
            for person in figures["persons"]:
                lines.append(f"  person {person['person']} ({person['frames']} frames): {_error_medians(person)}")
    if len(evaluation) < 2:
        return lines
    first, last = evaluation[0], evaluation[-1]
    before, after = first.get("loco_median_px_per_joint"), last.get("loco_median_px_per_joint")
    if before and after:
        changes = ", ".join(f"{joint} {_number(before[joint])} -> {_number(after.get(joint))}" for joint in before)
        lines.append(f"{session_id} leave-one-camera-out per joint, round {first['round']} -> {last['round']} "
                     f"(px, medians): {changes}")
    return lines


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def _error_medians(figures: dict) -> str:
    def px(name: str) -> str:
        value = figures.get(f"{name}_median_px")
        return "n/a" if value is None else f"{value:.2f} px"

    limbs = figures.get("limb_stability_pct_median")
    return (f"reprojection {px('reprojection')}, leave-one-camera-out {px('loco')}, camera agreement "
            f"{px('camera_agreement')}, limb-length variation {'n/a' if limbs is None else f'{limbs:.2f} %'} (medians)")


def config_from_options(model: type, **options):
    """`model` (a pydantic config) from the command's options, those not given left at their
    defaults; a bad value is a one-line HarvestError naming its option."""
    from pydantic import ValidationError

    try:
        return model(**{name: value for name, value in options.items() if value is not None})
    except ValidationError as err:
        first = err.errors()[0]
        option = "--" + str(first["loc"][0]).replace("_", "-") if first.get("loc") else model.__name__
        raise HarvestError(f"{option} {first.get('input')!r}: {first['msg']}") from None


def cmd_train3d(args: argparse.Namespace) -> int:
    from flows.display import stage_progress
    from harvest_tasks.products.single_view import SingleViewConfig, train3d

    config = config_from_options(SingleViewConfig, epochs=args.epochs, input_size=args.input_size,
                                 learning_rate=args.learning_rate)
    check_out(args.out, folder=False)
    with stage_progress() as progress:
        figures = train3d([str(s) for s in args.sessions], args.store, args.out, config,
                          round_index=args.round, progress=progress)
    print(json.dumps(figures, indent=1))
    return 0


def cmd_predict3d(args: argparse.Namespace) -> int:
    from harvest_tasks.products.single_view import parse_roi, predict_image_file

    print(json.dumps(predict_image_file(args.image, args.model, parse_roi(args.roi) if args.roi else None)))
    return 0
