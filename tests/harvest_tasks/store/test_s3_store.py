"""The store over s3:// against a local S3 server (moto), endpoint from HARVEST_S3_ENDPOINT."""

import importlib.util
import os
import uuid
from pathlib import Path

import numpy as np
import pytest
from moto.server import ThreadedMotoServer

from harvest_tasks import stages
from harvest_tasks.session.loading import load_session
from harvest_tasks.store.done import mark_done, pending_chunks, reset_stage
from harvest_tasks.store.layout import open_session, require_array, round_group
from harvest_tasks.products.rounds import finished_round_group
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig
from tests.conftest import REPO_ROOT

REPO = REPO_ROOT
pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def s3_endpoint():
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HARVEST_S3_ENDPOINT", endpoint)
        mp.setenv("AWS_ACCESS_KEY_ID", "testing")
        mp.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        mp.setenv("AWS_DEFAULT_REGION", "us-east-1")
        for name in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL"):
            mp.delenv(name, raising=False)
        yield endpoint
    server.stop()


def _create_buckets_module():
    spec = importlib.util.spec_from_file_location("create_buckets", REPO / "deploy" / "create_buckets.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def bucket(s3_endpoint):
    """A fresh bucket, made by the compose `create-buckets` job's own script."""
    name = f"harvest-{uuid.uuid4().hex[:12]}"
    _create_buckets_module().create_buckets([name, name])  # twice: idempotent
    return name


@pytest.mark.slow
def test_create_buckets_is_idempotent(s3_endpoint, capsys):
    create = _create_buckets_module()
    assert create.main(["s3://harvest-a", "harvest-b"]) == 0
    assert create.main(["harvest-a"]) == 0
    out = capsys.readouterr().out
    assert "bucket harvest-a created" in out
    assert "bucket harvest-b created" in out
    assert "bucket harvest-a exists" in out


@pytest.mark.slow
def test_round_trip_and_done_markers_over_s3(bucket):
    store_uri = f"s3://{bucket}/prefix/store"
    session = open_session(store_uri, "sess", joint_names=["a", "b"])
    group = round_group(session, 0)
    array = require_array(group, "mean", (10, 2, 3), np.float32, chunk_frames=4, fill_value=np.nan)
    values = np.arange(60, dtype=np.float32).reshape(10, 2, 3)
    array[:] = values
    reset_stage(group, "ps", {"key": "k1"}, 3)
    mark_done(group, "ps", 3, 1)

    reopened = round_group(open_session(store_uri, "sess", mode="r"), 0, create=False)
    assert reopened.attrs["stages"]["ps"] == {"key": "k1"}
    assert np.array_equal(reopened["mean"][:], values)
    assert reopened["mean"].chunks == (4, 2, 3)
    assert pending_chunks(reopened, "ps", 3) == [0, 2]
    assert list(open_session(store_uri, "sess", mode="r").attrs["joint_names"]) == ["a", "b"]

    # The objects really are in the bucket under the prefix, one per frame chunk.
    import s3fs

    fs = s3fs.S3FileSystem(client_kwargs={"endpoint_url": os.environ["HARVEST_S3_ENDPOINT"]}, skip_instance_cache=True)
    keys = fs.find(f"{bucket}/prefix/store/sess.zarr/round-0/mean")
    assert sum("/c/" in key for key in keys) == 3


@pytest.mark.slow
def test_stages_on_synthetic_session_with_s3_store(bucket, tmp_path):
    synthetic = make_synthetic_session(tmp_path / "walk", num_frames=8, seed=0)
    store_uri = f"s3://{bucket}/stores/run"
    config = PipelineConfig(chunk_frames=4)
    ctx = stages.HarvestContext(load_session(synthetic.path), store_uri, config)
    results = [getattr(stages, f"{stage}_stage")(ctx) for stage in stages.STAGES]
    assert [r.stage for r in results] == list(stages.STAGES)
    assert results[-1].uri.startswith(f"s3://{bucket}/stores/run/")

    session_id = ctx.session.session_id
    mean = finished_round_group(store_uri, session_id)["mean"][:, 0]
    assert mean.shape == synthetic.joints3d.shape
    error = np.linalg.norm(mean - synthetic.joints3d, axis=-1)
    assert np.isfinite(error).all()
    assert error.mean() < 0.06

    again = stages.HarvestContext(load_session(synthetic.path), store_uri, config)
    assert [getattr(stages, f"{s}_stage")(again).chunks_computed for s in stages.STAGES] == [0] * len(stages.STAGES)
