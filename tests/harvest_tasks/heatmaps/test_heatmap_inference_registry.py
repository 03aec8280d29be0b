"""The heatmap model registry: BlazePose-Full, our hourglass, a user's own class with a checkpoint."""

from __future__ import annotations

import os
import sys
import textwrap

import cv2
import pytest
import torch

from tests.conftest import skip_or_fail
from harvest_tasks.geometry.crops import Roi, crop_roi
from harvest_tasks.heatmaps.models.blazepose import COCO17_NAMES, INPUT_SIZE, to_input_tensor
from harvest_tasks.heatmaps.models.cache import FetchError
from harvest_tasks.heatmaps.models.fetch import pull_demo_video
from harvest_tasks.heatmaps.checkpoints import state_dict_sha256
from harvest_tasks.heatmaps.heatmap_model import HeatmapModel
from harvest_tasks.heatmaps.models.hourglass import StackedHourglass
from harvest_tasks.heatmaps.registry import load_heatmap_model, parse_model_spec

TINY_NET = textwrap.dedent('''
    import torch
    from torch import nn

    class TinyNet(nn.Module):
        """256 RGB -> 17 x 64 x 64 logits: two convs and a 4x average pool."""

        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 8, 3, padding=1)
            self.head = nn.Conv2d(8, 17, 1)

        def forward(self, x):
            return self.head(torch.relu(nn.functional.avg_pool2d(self.conv(x), 4)))

    class WrongOutput(TinyNet):
        def forward(self, x):
            return super().forward(x)[:, :5]

    class Scores(TinyNet):
        outputs_logits = False
        heatmap_offset = 0.0
        joint_names = tuple(f"j{i}" for i in range(17))
''')


@pytest.fixture(scope="module")
def blazepose():
    try:
        return load_heatmap_model("blazepose-full", device="cpu")
    except FetchError as exc:
        skip_or_fail(f"cannot download the mediapipe wheel: {exc}")


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    (tmp_path / "tiny_heatmap_net.py").write_text(TINY_NET)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("tiny_heatmap_net", None)
    yield __import__("tiny_heatmap_net")
    sys.modules.pop("tiny_heatmap_net", None)


@pytest.mark.model
def test_blazepose_heatmaps_on_a_person(blazepose):
    assert isinstance(blazepose, HeatmapModel)
    assert blazepose.model_id == "blazepose-full"
    assert (blazepose.input_size, blazepose.heatmap_size) == (256, 64)
    assert blazepose.joint_names == COCO17_NAMES
    assert blazepose.heatmap_offset == 0.0
    assert len(blazepose.weights_sha256) == 64
    assert blazepose.weights_sha256 == state_dict_sha256(blazepose.module)
    try:
        path = pull_demo_video("cam01")
    except FetchError as exc:
        skip_or_fail(f"cannot download the pose2sim wheel: {exc}")
    cap = cv2.VideoCapture(str(path))
    image = cv2.cvtColor(cap.read()[1], cv2.COLOR_BGR2RGB)
    cap.release()
    person = Roi(420.0, 750.0, 1100.0, 0.0)  # the subject of the first frame, as the detector finds him
    x = torch.cat([to_input_tensor(crop_roi(image, person, INPUT_SIZE)), torch.zeros(1, 3, 256, 256)])
    heatmaps = blazepose.heatmaps(x)
    assert heatmaps.shape == (2, 17, 64, 64)
    assert heatmaps.dtype == torch.float32
    assert float(heatmaps.min()) >= 0.0
    assert float(heatmaps.max()) <= 1.0
    peaks = heatmaps.flatten(2).amax(-1)
    assert (peaks[0] > 0.5).sum() >= 15  # a person: confident on (almost) every joint
    assert float(peaks[0].median()) > float(peaks[1].median())  # a black crop: less so
    assert not heatmaps.requires_grad
    with pytest.raises(ValueError, match=r"expected crops \(B, 3, 256, 256\)"):
        blazepose.heatmaps(torch.zeros(1, 3, 128, 128))


@pytest.mark.slow
def test_user_model_round_trip(user_module, tmp_path):
    torch.manual_seed(1)
    net = user_module.TinyNet()
    checkpoint = tmp_path / "ckpt.pt"
    torch.save({"state_dict": net.state_dict()}, checkpoint)
    model = load_heatmap_model(f"torch:tiny_heatmap_net:TinyNet@{checkpoint}", device="cpu")
    assert model.model_id == f"torch:tiny_heatmap_net:TinyNet@{checkpoint}"
    assert model.weights_sha256 == state_dict_sha256(net)
    x = torch.rand(3, 3, 256, 256)
    with torch.no_grad():
        expected = torch.sigmoid(net(x))
    torch.testing.assert_close(model.heatmaps(x), expected)
    # class attributes describe outputs that are scores already, and other joints
    scores = load_heatmap_model(f"torch:tiny_heatmap_net:Scores@{checkpoint}", device="cpu")
    assert scores.joint_names[0] == "j0"
    assert scores.heatmap_offset == 0.0
    with torch.no_grad():
        torch.testing.assert_close(scores.heatmaps(x), net(x).clamp_min(0))


@pytest.mark.slow
def test_user_model_errors_are_one_line(user_module, tmp_path):
    foreign = tmp_path / "hourglass.pt"
    torch.save(StackedHourglass().state_dict(), foreign)
    with pytest.raises(ValueError) as err:
        load_heatmap_model(f"torch:tiny_heatmap_net:TinyNet@{foreign}", device="cpu")
    message = str(err.value)
    assert "\n" not in message
    assert "does not fit tiny_heatmap_net:TinyNet" in message
    assert "missing keys: conv.weight" in message
    assert "unexpected keys" in message

    wrong_shape = user_module.TinyNet().state_dict()
    wrong_shape["head.weight"] = torch.zeros(5, 8, 1, 1)
    path = tmp_path / "shape.pt"
    torch.save(wrong_shape, path)
    with pytest.raises(ValueError, match=r"shape of head\.weight \(5, 8, 1, 1\) in the checkpoint vs \(17, 8, 1, 1\)"):
        load_heatmap_model(f"torch:tiny_heatmap_net:TinyNet@{path}", device="cpu")

    pickled = tmp_path / "pickled.pt"
    torch.save(user_module.TinyNet(), pickled)  # a whole pickled module: refused, never unpickled
    with pytest.raises(ValueError, match="not a plain torch state dict"):
        load_heatmap_model(f"torch:tiny_heatmap_net:TinyNet@{pickled}", device="cpu")

    good = tmp_path / "good.pt"
    torch.save(user_module.TinyNet().state_dict(), good)
    with pytest.raises(ValueError, match=r"returned \(1, 5, 64, 64\), expected heatmaps \(1, 17, 64, 64\)"):
        load_heatmap_model(f"torch:tiny_heatmap_net:WrongOutput@{good}", device="cpu")
    with pytest.raises(ValueError, match="has no Missing"):
        load_heatmap_model(f"torch:tiny_heatmap_net:Missing@{good}", device="cpu")
    with pytest.raises(ValueError, match="cannot import"):
        load_heatmap_model(f"torch:no_such_module_xyz:Net@{good}", device="cpu")
    with pytest.raises(ValueError, match="does not exist"):
        load_heatmap_model(f"torch:tiny_heatmap_net:TinyNet@{tmp_path / 'nope.pt'}", device="cpu")


def test_model_specs():
    assert parse_model_spec("blazepose-full").checkpoint is None
    assert str(parse_model_spec("hourglass@/a/b.pt").checkpoint) == "/a/b.pt"
    spec = parse_model_spec("torch:my_pkg.net:Net@/x/ckpt.pt")
    assert (spec.name, spec.target, str(spec.checkpoint)) == ("torch", "my_pkg.net:Net", "/x/ckpt.pt")
    for bad, match in [("resnet", "unknown heatmap model"), ("torch:my_pkg.net:Net", "needs its weights"),
                       ("torch:my_pkg.net@/x.pt", "expected torch:"), ("hourglass@", "nothing after")]:
        with pytest.raises(ValueError, match=match):
            parse_model_spec(bad)


@pytest.mark.slow
def test_hourglass_forward_and_checkpoint(tmp_path):
    model = load_heatmap_model("hourglass", device="cpu")
    assert model.heatmap_offset == 0.5
    assert model.joint_names == COCO17_NAMES
    heatmaps = model.heatmaps(torch.rand(2, 3, 256, 256))
    assert heatmaps.shape == (2, 17, 64, 64)
    assert float(heatmaps.min()) >= 0
    assert len(model.module.forward_stacks(torch.rand(1, 3, 256, 256))) == 2
    assert load_heatmap_model("hourglass", device="cpu").weights_sha256 == model.weights_sha256  # seeded
    trained = StackedHourglass()
    path = tmp_path / "hg.pt"
    torch.save(trained.state_dict(), path)
    loaded = load_heatmap_model(f"hourglass@{path}", device="cpu")
    assert loaded.weights_sha256 == state_dict_sha256(trained) != model.weights_sha256


@pytest.mark.slow
def test_inference_models_are_loaded_once_per_spec_device_and_checkpoint(tmp_path):
    from harvest_tasks.heatmaps.shared_models import inference_model

    assert inference_model("hourglass", "cpu") is inference_model("hourglass", "cpu")
    assert inference_model("hourglass", "cpu") is not load_heatmap_model("hourglass", "cpu")  # training gets its own
    checkpoint = tmp_path / "hourglass.pt"
    torch.manual_seed(1)
    torch.save({"state_dict": StackedHourglass(num_joints=17).state_dict()}, checkpoint)
    first = inference_model(f"hourglass@{checkpoint}", "cpu")
    assert inference_model(f"hourglass@{checkpoint}", "cpu") is first
    torch.manual_seed(2)
    torch.save({"state_dict": StackedHourglass(num_joints=17).state_dict()}, checkpoint)
    os.utime(checkpoint, ns=(1, 1))  # a rewritten checkpoint: other size or mtime
    again = inference_model(f"hourglass@{checkpoint}", "cpu")
    assert again is not first
    assert again.weights_sha256 != first.weights_sha256


@pytest.mark.model
def test_shared_blazepose_networks_run_channels_last_on_a_cpu(blazepose):
    """The shared BlazePose networks are channels-last on a CPU (faster there), a model of one's
    own (to train) keeps the default layout, and the weights' hash is the same in both."""
    from harvest_tasks.heatmaps.shared_models import inference_model, load_detector

    shared = inference_model("blazepose-full", "cpu")
    for module in (shared.module, load_detector("cpu")):
        assert module.memory_format == torch.channels_last
        assert next(iter(module.layers.values())).weight.is_contiguous(memory_format=torch.channels_last)
    assert blazepose.module.memory_format == torch.contiguous_format
    assert shared.weights_sha256 == blazepose.weights_sha256
    assert all(p.is_contiguous() for p in inference_model("hourglass", "cpu").module.parameters())
