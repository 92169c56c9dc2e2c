"""The shared_data fixture: a missing ../shared/data skips locally and fails under CI (no silent skips there)."""
import pytest
from conftest import shared_data_dir


def test_missing_shared_data_fails_under_ci(tmp_path, monkeypatch):
    missing = tmp_path / "no_data"
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI=true"):
        shared_data_dir(missing)
    for unset in ("", "0", "false"):
        monkeypatch.setenv("CI", unset)
        with pytest.raises(pytest.skip.Exception):
            shared_data_dir(missing)
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception):
        shared_data_dir(missing)
    monkeypatch.setenv("CI", "1")
    assert shared_data_dir(tmp_path) == tmp_path                  # present: used, CI or not
