"""Camera, joint and session names become file names only when they are plain file names."""

import pytest

from storage_schemas.errors import HarvestError
from storage_schemas.file_names import UnsafeNameError, check_name, name_problem, safe_file_name


@pytest.mark.parametrize("name", ["cam01", "1", "Camera 2", "left_hip", "demo-single-person", "a.b", "kamera-é"])
def test_plain_names_pass(name):
    assert name_problem(name) is None
    assert safe_file_name("camera", name, ".json") == f"{name}.json"


@pytest.mark.parametrize("name, why", [
    ("../../x", "path separator"),
    ("a/b", "path separator"),
    ("a\\b", "path separator"),
    ("..", "is a path"),
    (".", "is a path"),
    ("", "empty"),
    ("cam\x00", "control character"),
    ("cam\n1", "control character"),
    (" cam", "white space"),
    ("x" * 256, "longer than 255 bytes"),
    (7, "not text"),
])
def test_names_that_are_not_plain_file_names_are_refused(name, why):
    assert why in name_problem(name)
    with pytest.raises(UnsafeNameError) as err:
        safe_file_name("camera", name, ".json")
    message = str(err.value)
    assert "\n" not in message
    assert f"camera name {name!r}" in message
    assert why in message


def test_check_name_raises_the_loaders_error_naming_where():
    class LoaderError(HarvestError):
        pass

    with pytest.raises(LoaderError, match=r"^rig\.toml: joint name '\.\./x' contains a path separator"):
        check_name("joint", "../x", "rig.toml", error=LoaderError)
    assert issubclass(UnsafeNameError, HarvestError)
