"""`skip_or_fail`: a test whose input (the real 2D model, the demo data, the Shelf data) is missing
skips on a workstation and fails in CI, with the same reason."""

import pytest

from tests.conftest import skip_or_fail

REASON = "cannot download the model: no network"


@pytest.mark.parametrize("value", [None, "", "0", "false", "False"])
def test_outside_ci_a_missing_input_skips(monkeypatch, value):
    if value is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", value)
    with pytest.raises(pytest.skip.Exception, match=REASON):
        skip_or_fail(REASON)


@pytest.mark.parametrize("value", ["true", "TRUE", "1"])
def test_in_ci_a_missing_input_fails_with_its_reason(monkeypatch, value):
    monkeypatch.setenv("CI", value)
    with pytest.raises(pytest.fail.Exception, match=REASON):
        skip_or_fail(REASON)
