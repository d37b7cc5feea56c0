"""The CLI's stage contract: exit code 2 with one line on bad input, no traceback without --debug; inspect."""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import one_line_error, sfcli
from pipelines.core import stores
from sfcli.cli import REMOVED_FLAGS, Device, Layout, Recipe, Runtime, Stage, app, hoisted


def test_unknown_flag_is_a_usage_error():
    proc = sfcli("ingest", "somewhere", "--no-such-flag")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "no-such-flag" in proc.stderr


def test_bad_config_key_names_file_and_key(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[synth]\nscnes = 3\n")
    line = one_line_error(sfcli("synth", str(tmp_path / "out"), "--config", str(cfg)))
    assert "bad.toml" in line and "scnes" in line
    assert not (tmp_path / "out").exists()


def test_debug_shows_the_traceback(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[synth]\nscenes = 'x'\n")
    proc = sfcli("synth", str(tmp_path / "out"), "--config", str(cfg), "--debug")
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_missing_dataset_root(tmp_path):
    line = one_line_error(sfcli("ingest", str(tmp_path / "nothing"), "--out", str(tmp_path / "i.zarr")))
    assert "nothing" in line


def test_synth_refuses_a_foreign_directory(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "precious.txt").write_text("keep")
    line = one_line_error(sfcli("synth", str(tmp_path / "mine"), "--overwrite"))
    assert "refusing" in line and (tmp_path / "mine" / "precious.txt").read_text() == "keep"


def test_inspect_store_as_json(tmp_path):
    g = stores.create_store(str(tmp_path / "s.zarr"), "ingest", {"synth": {}}, {"dataset": {"fingerprint": "f"}},
                            splits=["a", "b"])
    stores.put(g, "samples/split", np.array([0, 0, 1, -1], dtype=np.int8))
    stores.finalize(g, {})
    proc = sfcli("inspect", str(tmp_path / "s.zarr"), "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["stage"] == "ingest" and info["complete"] is True
    assert info["split_counts"] == {"a": 2, "b": 1, "(none)": 1}
    assert info["arrays"][0]["name"] == "samples/split" and info["arrays"][0]["shape"] == [4]
    table = sfcli("inspect", str(tmp_path / "s.zarr"))
    assert table.returncode == 0 and "samples/split" in table.stdout


def test_inspect_refuses_unknown_things_and_pickles(tmp_path):
    one_line_error(sfcli("inspect", str(tmp_path / "absent")))
    import pickle

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    ckpt = tmp_path / "evil.pt"
    ckpt.write_bytes(pickle.dumps({"x": Evil()}))
    line = one_line_error(sfcli("inspect", str(ckpt)))
    assert "weights-only" in line


def test_inspect_checkpoint(tmp_path):
    import torch

    from pipelines.core.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "e.pt", {"stage": "encoder", "model": {"w": torch.zeros(3, 2)}, "complete": True,
                                        "step": 7, "fingerprint": "abc", "config": {"model": {}},
                                        "upstream": {"ingest": {"fingerprint": "i"}}, "torch_rng": torch.zeros(4)})
    info = json.loads(sfcli("inspect", str(tmp_path / "e.pt"), "--json").stdout)
    assert info["stage"] == "encoder" and info["parameters"] == 6 and info["meta"] == {"step": 7}
    assert info["upstream"]["ingest"]["fingerprint"] == "i" and info["complete"] is True


# ----------------------------------------------------------------------------- one meaning per flag, help kept whole
def _words(text: str) -> str:
    """``text`` with every run of whitespace one space (the help wraps lines)."""
    return " ".join(text.split())


def _commands() -> dict:
    from typer.main import get_command

    from sfcli.cli import app

    return get_command(app).commands


@pytest.mark.parametrize("name", sorted(_commands()))
def test_every_commands_help_keeps_its_text(name):
    command = _commands()[name]
    shown = _words(CliRunner().invoke(app, [name, "--help"], terminal_width=100).output)
    for param in command.params:
        if getattr(param, "help", None):
            assert _words(param.help) in shown, (name, param.name)


@pytest.mark.parametrize("name, flag, choices", [("train", "--stage", Stage), ("costvolume", "--layout", Layout),
                                                 ("detect", "--runtime", Runtime), ("demo", "--recipe", Recipe),
                                                 ("features", "--device", Device)])
def test_fixed_choices_are_listed_in_the_help(name, flag, choices):
    shown = _words(CliRunner().invoke(app, [name, "--help"], terminal_width=100).output)
    assert f"{flag} <{'|'.join(c.value for c in choices)}>" in shown


def test_a_help_with_brackets_is_printed_whole():
    """What rich markup would eat: ``[synth]`` and ``[default: ...]`` inside a help text."""
    shown = _words(CliRunner().invoke(app, ["detect", "--help"], terminal_width=100).output)
    assert "(torch runtime default: work/encoder.pt; with --runtime onnx: checked against the export)" in shown


@pytest.mark.parametrize("command, old, new", sorted((c, o, n) for (c, o), n in REMOVED_FLAGS.items()))
def test_a_removed_spelling_is_refused_in_one_line_naming_the_new_one(command, old, new):
    result = CliRunner().invoke(app, [command, old, "x"])
    assert result.exit_code == 2
    assert one_line_error(result) == f"error: {command} {old} was renamed: use {new}"


def test_the_old_stage_name_is_refused_naming_the_new_one():
    for args in (["--stage", "head"], ["--stage=head"]):
        result = CliRunner().invoke(app, ["train", *args])
        assert result.exit_code == 2
        assert one_line_error(result) == "error: train --stage head was renamed: use --stage fusion"


def test_version_prints_the_packages():
    from pipelines import __version__

    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"sfcli {__version__}"


def test_quiet_and_debug_are_sfclis_own_wherever_they_stand(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[synth]\nscenes = 'x'\n")
    for args in (["--debug", "synth", str(tmp_path / "o"), "-c", str(cfg)], ["synth", str(tmp_path / "o"), "-c",
                                                                              str(cfg), "--debug"]):
        assert "Traceback" in sfcli(*args).stderr
    assert hoisted(["synth", "out", "-q", "--seed", "3"]) == ["-q", "synth", "out", "--seed", "3"]
