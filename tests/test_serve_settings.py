"""ServeSettings checks itself: create_app called from Python gets the rules of `cw-marl serve`."""

from pathlib import Path

import pytest

from cw_marl.model.validation import ConfigError
from cw_marl.serve.app import ServeSettings, create_app, is_loopback, read_token_file

MODELS = Path(__file__).resolve().parents[1] / "models"
TOKEN = "0123456789abcdef"


@pytest.mark.parametrize(("changes", "field"), [
    ({"models_dir": "/no/such/folder"}, "models_dir"),
    ({"host": "0.0.0.0"}, "host"),
    ({"token": "short"}, "token"),
    ({"token": "has a space in it ok"}, "token"),
    ({"port": 0}, "port"),
    ({"max_sessions": 0}, "max_sessions"),
    ({"idle_seconds": 0}, "idle_seconds"),
    ({"max_body_bytes": 10}, "max_body_bytes"),
    ({"max_batch": 0}, "max_batch"),
    ({"batch_wait_ms": -1}, "batch_wait_ms"),
    ({"forward_thread": 1}, "forward_thread"),
])
def test_bad_settings_are_refused_in_one_line_naming_the_field(changes, field):
    with pytest.raises(ConfigError) as err:
        create_app(ServeSettings(**{"models_dir": MODELS, **changes}))
    assert str(err.value).startswith(field) and "\n" not in str(err.value)


def test_a_public_bind_with_a_token_and_loopback_without_one_are_accepted():
    assert ServeSettings(models_dir=MODELS, host="0.0.0.0", token=TOKEN).token == TOKEN
    assert ServeSettings(models_dir=MODELS, host="::1").token is None
    assert is_loopback("localhost") and is_loopback("127.0.0.2") and not is_loopback("10.0.0.1")


def test_the_token_file_is_read_and_checked(tmp_path):
    good, bad = tmp_path / "good", tmp_path / "bad"
    good.write_text(TOKEN + "\n")
    bad.write_text("abc")
    assert read_token_file(good) == TOKEN and read_token_file(None) is None
    with pytest.raises(ConfigError, match="^token_file .*at least 16"):
        read_token_file(bad)
    with pytest.raises(ConfigError, match="^token_file "):
        read_token_file(tmp_path / "absent")
