import tomllib
from pathlib import Path

import pytest

from cli.main import main
from mcnd import configdoc
from mcnd.config import PRESETS, load_config, make_config

DOCS = Path(__file__).resolve().parents[2] / "docs" / "config.md"


def test_descriptions_come_from_the_source_comments():
    docs = {(d.section, d.name): d for d in configdoc.field_docs()}
    assert docs[("tracking", "downsample")].doc == "DBA grid stride (1/8 resolution)"
    # a comment on the wrapped closing line of a default still belongs to the field
    assert docs[("net", "peer_budgets")].doc.startswith('"AGENT=RATE[@BURST]"')
    assert docs[("mapping", "device")].type == "str"


@pytest.mark.parametrize("preset", PRESETS)
def test_commented_toml_loads_back_to_the_same_config(tmp_path, preset):
    cfg = load_config(preset, overrides=["mapping.iters=3", "net.connect=tcp/127.0.0.1:1"])
    text = configdoc.commented_toml(cfg)
    assert "  # Mapper:" in text
    p = tmp_path / "c.toml"
    p.write_text(text)
    tomllib.loads(text)
    assert load_config(path=p) == cfg


def test_every_key_has_a_description():
    missing = [f"{d.section}.{d.name}" for d in configdoc.field_docs() if not d.doc]
    assert not missing, f"config keys without a comment in mcnd/config.py: {missing}"


def test_docs_config_md_is_current():
    assert DOCS.read_text() == configdoc.markdown(), (
        "docs/config.md is stale: mcnd config show --markdown --out docs/config.md"
    )


def test_cli_show(tmp_path, capsys):
    assert main(["config", "show", "--preset", "gpu", "--set", "mapping.iters=7"]) == 0
    out = capsys.readouterr().out
    assert "iters = 7" in out and 'preset = "gpu"' in out
    assert main(["config", "show", "--preset", "nope"]) == 2
    assert "unknown preset" in capsys.readouterr().err
    f = tmp_path / "ref.md"
    assert main(["config", "show", "--markdown", "--out", str(f)]) == 0
    assert f.read_text() == configdoc.markdown()
    assert make_config("cpu").mapping.iters == 10
