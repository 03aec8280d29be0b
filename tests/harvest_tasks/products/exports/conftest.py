"""A finished multi-person round that the exports' tests share."""

import pytest
import torch
import zarr

from harvest_tasks.products.rounds import read_finished_persons
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.synthetic.multiperson import make_multiperson_session
from storage_schemas.configs import FusionConfig, PipelineConfig

ROOM_FRAMES = 12
ROOM_PEOPLE = 3
ROOM_PERSON_IDS = [2, 0, 1]  # ids are 0..P-1, each once: these in another order than the person axis


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """3 people of a synthetic keypoint session harvested by every stage, one entering late and
    leaving early; track ids apart from their positions along the person axis."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("room")
    synthetic = make_multiperson_session(root / "room", num_frames=ROOM_FRAMES, num_people=ROOM_PEOPLE)
    session = load_session(synthetic.path)
    store = str(root / "store")
    run_all_stages(HarvestContext(session, store, PipelineConfig(fusion=FusionConfig(grid_size=32))))
    # ids apart from the positions along the person axis (the tracker numbers them 0, 1, 2), so
    # that an export naming people by position fails
    table = zarr.open_array(str(root / "store" / f"{session.session_id}.zarr" / "round-0" / "persons"), mode="r+")
    table[:, 0] = ROOM_PERSON_IDS
    persons = read_finished_persons(store, session.session_id)
    assert len(persons) == ROOM_PEOPLE
    assert not persons[-1].present.all()  # the late person: absent frames to export
    return {"path": synthetic.path, "session": session, "store": store, "persons": persons}
