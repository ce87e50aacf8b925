"""A closed-loop run records the server config overrides its server ran with, and the card says
which rows had any."""
from types import SimpleNamespace

from dap_train.eval.closed_loop import card, harness


def test_server_env_keeps_the_config_overrides_only(monkeypatch):
    for k in [k for k in list(harness.os.environ) if k.startswith("DAP_")]:
        monkeypatch.delenv(k)
    started = SimpleNamespace(model_dir="../models/dap-v2")
    assert harness.server_env(started) is None
    monkeypatch.setenv("DAP_POST_TUNE__ROAD_GUARD", "true")
    monkeypatch.setenv("DAP_CONFIG", "/etc/dap.toml")
    monkeypatch.setenv("DAP_VENV", "/somewhere/venv")  # not a config key
    assert harness.server_env(started) == {"DAP_CONFIG": "/etc/dap.toml", "DAP_POST_TUNE__ROAD_GUARD": "true"}
    # A run against a server it did not start cannot say how that one was configured.
    assert harness.server_env(SimpleNamespace(model_dir=None)) is None


def test_the_card_names_the_rows_with_overrides():
    runs = {"a": {"server_env": {"DAP_POST_TUNE__ROAD_GUARD": "true"}}, "b": {"server_env": None}, "c": {}}
    note = card._server_env_note(runs, ["a", "b", "c"])
    assert "a ran with `DAP_POST_TUNE__ROAD_GUARD=true`" in note and "b ran" not in note
    assert card._server_env_note(runs, ["b", "c"]) == ""
