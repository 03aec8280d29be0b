"""The identities' lineage in the store: the persons stage keeps it as the persons table's attribute,
the products' reader gives it back as it was made; a damaged table or lineage is a one-line error
naming it, exit 2 from export and evaluate, and nothing is written."""

import json
import shutil

import numpy as np
import pytest
import zarr

from flows.cli import main
from harvest_tasks.identity import identify_people
from harvest_tasks.products.rounds import finished_round_group, read_finished_persons, round_lineage
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.lineage import LINEAGE_ATTRIBUTE, StoredLineage, lineage_attribute, parse_lineage
from harvest_tasks.synthetic.identity_scenes import scene_detections
from harvest_tasks.synthetic.multiperson import make_multiperson_session, multiperson_walks
from storage_schemas.configs import FusionConfig, PipelineConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
GAP = 15


@pytest.fixture(scope="module")
def gap_scene():
    """Three people, the first out of every view for GAP frames: its two tracklets are linked."""
    truth = multiperson_walks(80, 3, 30.0, SKELETON, seed=0)
    truth[20:20 + GAP, 0] = np.nan
    frames, _ = scene_detections(truth, seed=0)
    return identify_people(frames, SKELETON.edge_indices, 30.0)


def test_the_lineage_s_json_parses_back_as_it_was_made(gap_scene):
    lineage = gap_scene.lineage
    value = json.loads(json.dumps(lineage_attribute(lineage, first_frame=100)))
    stored = parse_lineage(value, len(gap_scene.persons), "the lineage")
    assert [(t.first_frame, t.last_frame, t.identity) for t in stored.tracklets] == \
        [(100 + t.start, 100 + t.last, t.identity) for t in lineage.tracklets]
    assert [tuple(path) for path in stored.identities] == list(lineage.identities)
    assert [(k.before, k.after, k.gap) for k in stored.links] == [(k.before, k.after, k.gap) for k in lineage.links]
    assert [k.cost for k in stored.links] == pytest.approx([k.cost for k in lineage.links])
    assert any(k.gap == GAP + 1 for k in stored.links)
    assert (stored.doubles_merged, stored.ambiguity_ends, stored.speed_vetoes) == \
        (lineage.doubles_merged, lineage.ambiguity_ends, lineage.speed_vetoes)


def damaged_lineages(value: dict) -> dict[str, tuple[object, str]]:
    """Damaged copies of a lineage's JSON, each with what its message names."""
    fewer = dict(value, identities=value["identities"][:-1])
    stranger = dict(value, identities=[list(reversed(value["identities"][0])) + [len(value["tracklets"]) + 5],
                                       *value["identities"][1:]])
    link = value["links"][0]
    other = next(path for path in value["identities"] if link["before"] not in path)
    crossed = dict(value, links=[dict(link, after=other[0])])
    return {"text": ("{not json", "valid dictionary"),
            "missing key": ({k: v for k, v in value.items() if k != "links"}, "links"),
            "wrong type": (dict(value, doubles_merged="two"), "doubles_merged"),
            "an identity too few": (fewer, "identities for"),
            "a tracklet not its own": (stranger, "identity 0 names tracklet"),
            "a link across identities": (crossed, "joins no identity"),
            }


def test_a_damaged_lineage_is_one_line_naming_it(gap_scene):
    value = lineage_attribute(gap_scene.lineage, 0)
    for case, (damaged, fragment) in damaged_lineages(value).items():
        with pytest.raises(StoreError) as error:
            parse_lineage(damaged, len(gap_scene.persons), "the identity lineage of s/round-0/persons")
        message = str(error.value)
        assert "\n" not in message and "the identity lineage of s/round-0/persons" in message, case
        assert fragment in message, (case, message)


@pytest.fixture(scope="module")
def crowd(tmp_path_factory):
    root = tmp_path_factory.mktemp("lineage")
    synthetic = make_multiperson_session(root / "crowd", num_frames=12, num_people=3)
    session = load_session(synthetic.path)
    store = root / "store"
    run_all_stages(HarvestContext(session, str(store), PipelineConfig(fusion=FusionConfig(grid_size=32))))
    return {"session": session, "path": synthetic.path, "store": store}


def round_path(store, session) -> str:
    return str(store / f"{session.session_id}.zarr" / "round-0")


@pytest.mark.slow
def test_the_persons_stage_keeps_the_lineage_and_the_reader_gives_it_back(crowd):
    session = crowd["session"]
    group = finished_round_group(str(crowd["store"]), session.session_id)
    lineage = round_lineage(group)
    assert isinstance(lineage, StoredLineage)
    table = group["persons"][:]
    present = group["present"][:]
    start = int(group.attrs.get("frame_start", 0))
    assert len(lineage.identities) == len(table) == present.shape[1]
    for column, person_id in enumerate(table[:, 0]):
        frames = set()
        for index in lineage.identities[person_id]:
            tracklet = lineage.tracklets[index]
            assert tracklet.identity == person_id
            frames |= set(range(tracklet.first_frame, tracklet.last_frame + 1))
        # its tracklets are the frames the person is present in (session frames, as the table's)
        assert frames == set((start + np.flatnonzero(present[:, column])).tolist())
        assert min(frames) == table[column, 1] and max(frames) == table[column, 2]
    assert [p.person_id for p in read_finished_persons(str(crowd["store"]), session.session_id)] == \
        table[:, 0].tolist()


def damage_table(path: str, values: np.ndarray) -> None:
    """The persons table at `path` replaced by `values`, its lineage kept."""
    lineage = dict(zarr.open_array(path, mode="r").attrs)[LINEAGE_ATTRIBUTE]
    table = zarr.create_array(store=path, shape=values.shape, dtype=values.dtype, overwrite=True)
    table[...] = values
    table.attrs[LINEAGE_ATTRIBUTE] = lineage


def damage_lineage(path: str, value) -> None:
    zarr.open_array(path, mode="r+").attrs[LINEAGE_ATTRIBUTE] = value


DAMAGES = {
    "table of another shape": (lambda path, table, lineage: damage_table(path, table[:, :3]), "has shape"),
    "ids not 0..P-1": (lambda path, table, lineage: damage_table(path, np.concatenate([table[:1], table[:-1]])),
                       "not 0..2 each once"),
    "lineage not a lineage": (lambda path, table, lineage: damage_lineage(path, "garbage"), "identity lineage"),
    "lineage of fewer identities": (lambda path, table, lineage: damage_lineage(
        path, dict(lineage, identities=lineage["identities"][:-1])), "2 identities for 3 persons"),
    "table that does not parse": (lambda path, table, lineage: open(f"{path}/zarr.json", "w").write("{oops"),
                                  "persons"),
}


@pytest.mark.slow
@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_table_or_lineage_is_one_line_and_exit_2_with_nothing_written(crowd, tmp_path, capfd, damage):
    session = crowd["session"]
    store = tmp_path / "store"
    shutil.copytree(crowd["store"], store)
    table_path = f"{round_path(store, session)}/persons"
    lineage = dict(zarr.open_array(table_path, mode="r").attrs)[LINEAGE_ATTRIBUTE]
    damaging, fragment = DAMAGES[damage]
    damaging(table_path, zarr.open_array(table_path, mode="r")[:], lineage)
    for command in (["export", crowd["path"], "--store", store, "--format", "npz", "--out", tmp_path / "out.npz"],
                    ["export", crowd["path"], "--store", store, "--format", "trc", "--out", tmp_path / "trc"],
                    ["evaluate", crowd["path"], "--store", store, "--out", tmp_path / "evaluation"]):
        code = main([str(a) for a in command])
        err = capfd.readouterr().err
        lines = [line for line in err.splitlines() if line.startswith("harvest: error:")]
        assert code == 2 and len(lines) == 1, (command[0], err)
        assert "round-0/persons" in lines[0] and fragment in lines[0], lines[0]
        assert "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]
