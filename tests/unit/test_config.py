import pytest

from mcnd.config import PRESETS, dumps_config, load_config, make_config
from mcnd.errors import InputError


@pytest.mark.parametrize("preset", PRESETS)
def test_dump_load_round_trip(tmp_path, preset):
    cfg = make_config(preset)
    p = tmp_path / "c.toml"
    p.write_text(dumps_config(cfg))
    assert load_config(path=p) == cfg


def test_overrides_are_typed():
    cfg = load_config(
        "cpu", overrides=["mapping.iters=20", "net.connect=tcp/127.0.0.1:1,tcp/127.0.0.1:2"]
    )
    assert cfg.mapping.iters == 20
    assert cfg.net.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]


@pytest.mark.parametrize(
    "item, needle",
    [
        ("mapping.nope=1", "unknown config key"),
        ("mapping.iters=abc", "integer"),
        ("x", "key=value"),
    ],
)
def test_bad_overrides_name_the_key(item, needle):
    with pytest.raises(InputError, match=needle):
        load_config("cpu", overrides=[item])


def test_bad_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[mapping\n")
    with pytest.raises(InputError, match="bad.toml"):
        load_config(path=p)
    with pytest.raises(InputError, match="unknown preset"):
        make_config("huge")
