"""Configs: strict TOML -> frozen dataclasses, round trips, shipped files."""
import dataclasses
from pathlib import Path

import pytest

from conftest import REPO
from pipelines.core.config import Config, config_to_toml, fingerprint, load_config, replace_section, shipped_config
from pipelines.core.contract import StageError

CONFIGS = REPO / "configs"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("name", ["tiny.toml", "synthetic.toml", "nuscenes-r50.toml"])
def test_shipped_configs_load_and_round_trip(name, tmp_path):
    cfg = load_config(CONFIGS / name)
    again = load_config(_write(tmp_path, config_to_toml(cfg)))
    assert again == cfg
    assert fingerprint(dataclasses.asdict(again)) == fingerprint(dataclasses.asdict(cfg))


def test_synthetic_config_is_the_embedded_default():
    assert load_config(None) == load_config(CONFIGS / "synthetic.toml")
    assert shipped_config("tiny.toml").read_text() == (CONFIGS / "tiny.toml").read_text()


def test_configs_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Config().synth.scenes = 3  # type: ignore[misc]


@pytest.mark.parametrize("text, words", [
    ("[synth]\nscnes = 3\n", ["[synth]", "unknown key 'scnes'"]),
    ("[nope]\nx = 1\n", ["unknown key 'nope'"]),
    ("[synth]\nscenes = 'many'\n", ["[synth] scenes", "expected an integer"]),
    ("[synth]\nscenes = 2.5\n", ["[synth] scenes", "expected an integer"]),
    ("[synth]\nimage_scale = true\n", ["[synth] image_scale", "expected a number"]),
    ("[synth]\nversion = 3\n", ["[synth] version", "expected a string"]),
    ("synth = 3\n", ["[synth]", "expected a table"]),
    ("[synth\n", ["not valid TOML"]),
])
def test_bad_configs_name_the_key(tmp_path, text, words):
    with pytest.raises(StageError) as e:
        load_config(_write(tmp_path, text))
    assert "c.toml" in str(e.value)
    for w in words:
        assert w in str(e.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(StageError, match="config file not found"):
        load_config(tmp_path / "absent.toml")


def test_ints_are_accepted_for_floats_and_overrides_are_checked():
    cfg = replace_section(Config(), "synth", image_scale=1, scenes=3, seed=None)
    assert cfg.synth.image_scale == 1.0 and isinstance(cfg.synth.image_scale, float)
    assert cfg.synth.scenes == 3 and cfg.synth.seed == Config().synth.seed
    with pytest.raises(StageError, match="scenes"):
        replace_section(Config(), "synth", scenes="x")


def test_a_section_keeps_its_own_defaults_for_keys_left_out(tmp_path):
    cfg = load_config(_write(tmp_path, "[train_encoder]\nsteps = 10\n"))
    assert cfg.train_encoder.steps == 10
    assert cfg.train_encoder.velocity_weight == Config().train_encoder.velocity_weight == 0.2
    assert cfg.train.velocity_weight == 1.0
