"""Configs: strict TOML -> frozen dataclasses, round trips, shipped files."""
import dataclasses
import tomllib
from pathlib import Path

import pytest

from conftest import REPO, one_line_error, sfcli
from pipelines.core.config import (
    Config,
    TrainConfig,
    apply_overrides,
    config_to_dict,
    config_to_toml,
    fingerprint,
    load_config,
    replace_section,
    require_same_sections,
    schedule_steps,
    shipped_config,
    stored_config,
)
from pipelines.core.contract import StageError
from pipelines.core.geometry import BevGrid
from pipelines.model.checkpoints import encoder_model

CONFIGS = REPO / "configs"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


SHIPPED = ["tiny.toml", "synthetic.toml", "synthetic-long.toml", "nuscenes-r50.toml", "nuscenes-r50-cbgs.toml",
           "nuscenes-r50-cached.toml", "nuscenes-mini.toml"]


@pytest.mark.parametrize("name", SHIPPED)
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
    ("[model]\nstereo_head_channels = 8\n", ["'stereo_head_channels' is from an earlier version",
                                              "stereo_cost_widths", "sfcli train --stage encoder"]),
    ("[model]\nneck_channels = 64\n", ["'neck_channels' is from an earlier version", "reference's layout",
                                       "retrain phase 1"]),
    ("[model]\nbev_strides = [2, 2]\n", ["bev_widths and bev_strides: 3 stages each"]),
    ("[model]\nbev_out_channels = 30\n", ["bev_out_channels = 30", "divide by 4"]),
    ("[model]\nbackbone_frozen_stages = 5\n", ["backbone_frozen_stages = 5", "[-1, 4]"]),
    ("[grid]\nx_min = -49.6\nx_max = 49.6\ncell = 0.8\n", ["[grid] 128 x 124 cells", "a multiple of 8"]),
    ("[data]\nimage_size = [128, 330]\n", ["image_size = [128, 330]", "multiple of 32"]),
    ("[train_fusion]\ndepth_warmup = 10\n", ["[train_fusion] depth_warmup = 10", "phase 2 has no depth-only warm-up"]),
    ("[train_encoder]\nsteps = 50\ndepth_warmup = 50\n", ["depth_warmup = 50", "fewer steps than the 50"]),
    ("[train_encoder]\ndepth_warmup = -1\n", ["depth_warmup = -1", "0 (off)"]),
    ("[train_encoder]\nencoder = \"trained\"\n", ["[train_encoder] encoder = 'trained'", "[train_fusion] encoder"]),
    ("[train_fusion]\nencoder = \"end_to_end\"\n", ["'end_to_end' is not one of 'frozen', 'trained'"]),
    ("[model]\nfusion = \"sum\"\n", ["'sum' is not one of 'residual', 'concat'"]),
    ("[model]\nfusion = \"concat\"\nfusion_channels = 0\n", ["fusion_channels = 0", "at least 1"]),
    ("[train]\nsteps = 5\n", ["section [train] is now [train_fusion]"]),
    ("[synth]\nframes = 5\n", ["[synth] frames is now [synth] keyframes"]),
    ("[model]\nbev_bearing = false\n", ["[model] bev_bearing was removed", "docs/experiments/heading.md"]),
    ("[model]\nheading_frame = \"ego\"\n", ["[model] heading_frame was removed"]),
    ("[train_encoder]\nimage_heading_weight = 0.0\n", ["[train_encoder] image_heading_weight was removed"]),
])
def test_bad_configs_name_the_key(tmp_path, text, words):
    with pytest.raises(StageError) as e:
        load_config(_write(tmp_path, text))
    assert "c.toml" in str(e.value)
    for w in words:
        assert w in str(e.value)


def test_a_stored_config_of_the_earlier_names_loads_and_a_switched_on_removed_ablation_is_refused():
    old = config_to_dict(load_config(CONFIGS / "tiny.toml"))
    old["train"] = old.pop("train_fusion")
    old["synth"]["frames"] = old["synth"].pop("keyframes")
    old["model"].update(bev_bearing=False, heading_frame="ego")
    old["train_encoder"]["image_heading_weight"] = 0.0
    assert stored_config(old) == load_config(CONFIGS / "tiny.toml")
    old["model"]["heading_frame"] = "ray"
    with pytest.raises(StageError, match=r"\[model\] heading_frame is switched on"):
        stored_config(old)


def test_an_old_section_in_set_names_the_new_one():
    with pytest.raises(StageError, match=r"section \[train\] is now \[train_fusion\]"):
        apply_overrides(Config(), ["train.lr=1e-3"])


def test_an_encoder_of_the_earlier_stereo_cost_head_is_refused_in_one_line():
    """Its stored config names the retired key: the loaders refuse it before building a model."""
    stored = config_to_dict(load_config(REPO / "configs" / "tiny.toml"))
    model = dict(stored["model"])
    model["stereo_head_channels"] = model.pop("stereo_cost_widths")[0]
    with pytest.raises(StageError, match="retrain phase 1") as e:
        encoder_model({"config": {**stored, "model": model}, "model": {}})
    assert "\n" not in str(e.value)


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
    assert cfg.train_fusion.velocity_weight == 1.0


# ----------------------------------------------------------------------------- shipped configs, schedules, --set
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_configs_spell_out_every_key(name):
    raw = tomllib.loads((CONFIGS / name).read_text())
    assert raw == config_to_dict(load_config(CONFIGS / name))


def test_nuscenes_r50_resolves_to_the_papers_settings():
    cfg = load_config(CONFIGS / "nuscenes-r50.toml")
    m, d, p1, p2 = cfg.model, cfg.data, cfg.train_encoder, cfg.train_fusion
    assert d.image_size == (256, 704) and (m.backbone_depth, m.backbone_base) == (50, 64)
    assert (m.depth_bins, m.depth_min, m.depth_max, m.depth_step) == (112, 2.0, 58.0, 0.5)
    assert (m.context_channels, m.stereo_k, m.stereo_sigma, m.stereo) == (80, 7, 2.0, True)
    assert cfg.grid == BevGrid(-51.2, 51.2, -51.2, 51.2, 0.8) and cfg.grid.shape == (128, 128)
    assert (p1.epochs, p1.velocity_weight, p2.epochs, p2.velocity_weight) == (6.0, 0.2, 18.0, 1.0)
    for t in (p1, p2):
        assert (t.lr, t.weight_decay, t.batch_size * 8) == (2e-4, 1e-7, 64)  # 1e-7: the reference without CBGS
        assert (t.ema, t.ema_warmup) == (0.999, 2000)  # the reference's ExpMomentumEMA, momentum 0.001
    # the reference's modules (issue 19 rows 1, 4, 5, 8): frozen stem, 4 x 128 neck, 256-wide depth net with DCN,
    # BEV strides 2, 2, 2 with a 4 x 64 neck, z from -10 to 10 m, test images resized by 0.44 + 0.04
    assert (m.backbone_frozen_stages, m.neck_level_channels, m.depth_channels, m.depth_blocks, m.depth_dcn) == (
        0, 128, 256, 3, True)
    assert (m.bev_widths, m.bev_strides, m.bev_out_channels, m.head_channels) == ((160, 320, 640), (2, 2, 2), 256, 64)
    assert (m.z_min, m.z_max, d.test_resize) == (-10.0, 10.0, 0.04)
    assert (m.stereo_channels, m.stereo_cost_widths) == (64, (16, 8))
    # the reference's experiment: phase 2 end to end, the concat fusion to 160, resize_lim (0.38, 0.55) of 0.44
    assert (p2.encoder, m.fusion, m.fusion_channels) == ("trained", "concat", 160)
    assert abs(0.44 * (1 + d.resize_jitter[0]) - 0.38) < 1e-6 and abs(0.44 * (1 + d.resize_jitter[1]) - 0.55) < 1e-9
    assert (schedule_steps(p1, 28130, ranks=8), schedule_steps(p2, 28130, ranks=8)) == (2638, 7912)  # the header's


def test_nuscenes_r50_cached_is_nuscenes_r50_staged_with_the_whole_image_schedule_in_phase_1():
    plain, cached = load_config(CONFIGS / "nuscenes-r50.toml"), load_config(CONFIGS / "nuscenes-r50-cached.toml")
    p1, p2 = cached.train_encoder, cached.train_fusion
    assert (p1.epochs, p2.epochs, p2.encoder) == (24.0, 18.0, "frozen")
    assert (schedule_steps(p1, 28130, ranks=8), schedule_steps(p2, 28130, ranks=8)) == (10549, 7912)  # the header's
    a, b = config_to_dict(plain), config_to_dict(cached)
    assert {s: {k for k in a[s] if a[s][k] != b[s][k]} for s in a if a[s] != b[s]} == {
        "train_encoder": {"epochs"}, "train_fusion": {"encoder"}}


def test_nuscenes_r50_cbgs_is_nuscenes_r50_with_the_references_cbgs_schedule():
    plain, cbgs = load_config(CONFIGS / "nuscenes-r50.toml"), load_config(CONFIGS / "nuscenes-r50-cbgs.toml")
    assert (plain.data.cbgs, cbgs.data.cbgs) == (False, False)     # the reference's "CBGS" resamples nothing
    p1, p2 = cbgs.train_encoder, cbgs.train_fusion
    # the reference's iterations at batch 64: phase 1 6 x 439 = 2634, phase 2 20 x 1999 - 2634 = 37346, its
    # "CBGS epochs" being int(28130 // 64 * 4.554) = 1999 iterations
    assert (p1.epochs, p2.epochs, p1.weight_decay, p2.weight_decay) == (6.0, 84.9677, 1e-2, 1e-2)
    assert int(28130 // 64 * 4.554) == 1999 and 0 < (20 * 1999 - 6 * 439) * 64 / 28130 - p2.epochs < 1e-4
    assert (schedule_steps(p1, 28130, ranks=8), schedule_steps(p2, 28130, ranks=8)) == (2638, 37346)
    changed = {"train_encoder": {"weight_decay"}, "train_fusion": {"epochs", "weight_decay"}}
    a, b = config_to_dict(plain), config_to_dict(cbgs)
    assert {s: {k for k in a[s] if a[s][k] != b[s][k]} for s in a if a[s] != b[s]} == changed


def test_synthetic_and_tiny_resolve_to_their_cpu_scale():
    syn, tiny = load_config(CONFIGS / "synthetic.toml"), load_config(CONFIGS / "tiny.toml")
    assert (syn.synth.scenes, syn.synth.val_scenes, syn.synth.keyframes, syn.data.image_size) == (22, 2, 20, (128, 320))
    assert (syn.model.backbone_depth, syn.model.context_channels, syn.model.depth_bins) == (18, 32, 112)
    f = syn.train_fusion
    assert (syn.train_encoder.steps, f.steps, f.lr, f.epochs) == (800, 200, 2e-3, 0.0)
    assert (syn.grid.shape, syn.train_fusion.precision, syn.train_encoder.channels_last) == ((64, 64), "auto", True)
    assert (syn.train_encoder.lr_schedule, f.lr_schedule, f.warmup_steps) == ("constant", "constant", 0)
    assert (syn.train_encoder.depth_warmup, syn.train_fusion.depth_warmup) == (0, 0)
    assert (tiny.synth.scenes, tiny.synth.keyframes, tiny.data.image_size, tiny.train_encoder.steps) == \
        (2, 4, (64, 160), 6)
    assert (tiny.model.context_channels, tiny.model.bev_widths, tiny.train_fusion.steps) == (16, (16, 32, 64), 20)


def test_the_long_recipe_changes_only_the_budget_and_its_lr_schedule():
    syn, long = load_config(CONFIGS / "synthetic.toml"), load_config(CONFIGS / "synthetic-long.toml")
    assert (long.synth.scenes, long.synth.val_scenes, long.train_encoder.steps, long.train_fusion.steps) == \
        (36, 6, 4500, 800)
    same_world = dataclasses.replace(long.synth, scenes=syn.synth.scenes, val_scenes=syn.synth.val_scenes)
    assert (same_world, long.model, long.grid, long.data) == (syn.synth, syn.model, syn.grid, syn.data)
    assert (long.train_encoder.lr_schedule, long.train_encoder.warmup_steps, long.train_fusion.warmup_steps) == \
        ("cosine", 100, 40)
    assert long.train_encoder.depth_warmup == 0  # tried on the demo recipe only (docs/experiments/demo.md)
    budget = ("steps", "eval_every", "lr_schedule", "warmup_steps", "checkpoint_every", "depth_warmup")
    for a, b in ((long.train_encoder, syn.train_encoder), (long.train_fusion, syn.train_fusion)):
        assert dataclasses.replace(a, **{k: getattr(b, k) for k in budget}) == b


def test_schedule_in_epochs_becomes_steps_of_the_split():
    t = TrainConfig(steps=7, epochs=0.0, batch_size=2)
    assert schedule_steps(t, 1000) == 7
    t = dataclasses.replace(t, epochs=6.0, batch_size=8)
    assert schedule_steps(t, 28130, ranks=8) == 2638       # ceil(6 * 28130 / 64)
    assert schedule_steps(dataclasses.replace(t, epochs=0.001), 10) == 1


def test_set_overrides_are_typed_and_recorded():
    cfg = apply_overrides(Config(), ["train_fusion.lr=1e-3", "data.image_size=[64, 160]", "model.stereo=false",
                                     "synth.version=v1.0-x", "train_encoder.epochs=2"])
    assert (cfg.train_fusion.lr, cfg.data.image_size, cfg.model.stereo, cfg.synth.version) == \
        (1e-3, (64, 160), False, "v1.0-x")
    assert cfg.train_encoder.epochs == 2.0 and "lr = 0.001" in config_to_toml(cfg)
    assert apply_overrides(cfg, []) is cfg
    for bad, words in (("train_fusion.lr=fast", "expected a number"), ("train_fusion.nope=1", "unknown key 'nope'"),
                       ("nope.x=1", "unknown section [nope]"), ("train_fusion.lr", "section.key=value"),
                       ("lr=1", "section.key=value"), ("train_fusion.precision=float16", "is not one of")):
        with pytest.raises(StageError) as e:
            apply_overrides(Config(), [bad])
        assert all(w in str(e.value) for w in words.split("|")), str(e.value)


def test_cli_set_is_saved_beside_the_output(tmp_path):
    out = tmp_path / "w"
    proc = sfcli("synth", str(out), "-c", str(CONFIGS / "tiny.toml"), "--set", "synth.scenes=1",
                 "--set", "synth.keyframes=2", "--set", "synth.val_scenes=0", "-q")
    assert proc.returncode == 0, proc.stderr
    saved = load_config(out / "sfcli-config.toml")
    assert (saved.synth.scenes, saved.synth.keyframes, saved.synth.val_scenes) == (1, 2, 0)
    assert saved.model == load_config(CONFIGS / "tiny.toml").model
    line = one_line_error(sfcli("synth", str(tmp_path / "x"), "--set", "synth.scenes=many"), "--set", "scenes")
    assert "expected an integer" in line and not (tmp_path / "x").exists()


def test_require_same_sections_names_the_first_difference():
    a = load_config(CONFIGS / "tiny.toml")
    b = dataclasses.replace(a, model=dataclasses.replace(a.model, context_channels=a.model.context_channels + 1))
    said = lambda name, key, x, y: f"[{name}] {key}: {x} vs {y}"  # noqa: E731
    require_same_sections(a, a, said)
    with pytest.raises(StageError, match=rf"^\[model\] context_channels: {a.model.context_channels} vs "
                                         rf"{a.model.context_channels + 1}$"):
        require_same_sections(a, b, said)
    require_same_sections(a, b, said, sections=("grid",))  # other sections are not compared
