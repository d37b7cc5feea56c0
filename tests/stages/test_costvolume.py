"""`sfcli costvolume`: both layouts against brute force and each other, resume, shards, refusals."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY_TOML, bilinear_reference
from pipelines.core.checkpoint import save_checkpoint
from pipelines.core.config import Config, config_to_dict, load_config, replace_section
from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import invert_transform
from pipelines.core.stores import create_store, finalize, open_store, provenance, put, state, stored_bytes
from pipelines.data import history_store as hs
from pipelines.data.history_store import HistoryReader
from pipelines.model.bev import FrameBevLayers
from pipelines.model.splat import depth_bin_centres, plan_splat, splat
from pipelines.stages import costvolume as cv

IMAGE, FEAT = (64, 128), (4, 8)     # network input and stride-16 feature map
ENCODER_FP = "enc-0123456789ab"


# ----------------------------------------------------------------------------- tiny upstream stores
def cv_config() -> Config:
    """tiny.toml shrunk to 2 scenes x 6 frames, a 64 x 64 grid and random features (no trained encoder)."""
    cfg = load_config(TINY_TOML)
    cfg = replace_section(cfg, "synth", scenes=2, val_scenes=1, keyframes=6, image_scale=0.05, objects=4,
                          distractors=0, structures=4, lidar_beams=4, lidar_azimuths=90)
    cfg = replace_section(cfg, "model", context_channels=8, depth_min=2.0, depth_max=34.0, depth_step=1.0)
    return replace_section(cfg, "grid", x_min=-25.6, x_max=25.6, y_min=-25.6, y_max=25.6, cell=0.8)


def resize_ida(hw: np.ndarray) -> np.ndarray:
    """Original pixel -> network pixel ``[..., 3, 3]`` for a plain resize to IMAGE (pixel-centre convention)."""
    sy, sx = IMAGE[0] / hw[..., 0], IMAGE[1] / hw[..., 1]
    ida = np.zeros(hw.shape[:-1] + (3, 3), np.float32)
    ida[..., 0, 0], ida[..., 0, 2], ida[..., 1, 1], ida[..., 1, 2] = sx, 0.5 * sx - 0.5, sy, 0.5 * sy - 0.5
    ida[..., 2, 2] = 1.0
    return ida


def write_features(out: Path, ingest: str, cfg: Config, encoder_fp: str = ENCODER_FP, seed: int = 0) -> str:
    """A complete features store of random context and softmax depth, in the lead's layout."""
    ing = open_store(ingest)
    n, m = int(ing.attrs["num_samples"]), cfg.model
    rng = np.random.default_rng(seed)
    g = create_store(out, "features", config_to_dict(cfg), {"ingest": provenance(ing),
                                                            "encoder": {"fingerprint": encoder_fp}},
                     num_frames=n, image_size=list(IMAGE), feature_hw=list(FEAT), context_channels=m.context_channels,
                     depth_bins={"min": m.depth_min, "max": m.depth_max, "step": m.depth_step})
    logits = torch.from_numpy(3 * rng.standard_normal((n, 6, m.depth_bins, *FEAT)))
    put(g, "frames/context", rng.standard_normal((n, 6, m.context_channels, *FEAT)).astype(np.float16))
    put(g, "frames/depth", logits.softmax(2).numpy().astype(np.float16))
    put(g, "frames/ida", resize_ida(np.asarray(ing["samples/image_hw"][:])))
    put(g, "done", np.ones(n, bool))
    finalize(g, {"num_frames": n})
    return str(out)


def random_layers(channels: int) -> FrameBevLayers:
    torch.manual_seed(0)
    layers = FrameBevLayers(channels)
    for mod in layers.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):  # non-trivial eval statistics
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
    return layers.eval()


def write_checkpoint(path: Path, cfg: Config, stage: str = "encoder") -> Path:
    model = {f"bev_layers.{k}": v for k, v in random_layers(cfg.model.context_channels).state_dict().items()}
    model["depth_net.weight"] = torch.zeros(3)                   # other encoder parts are ignored
    save_checkpoint(path, {"stage": stage, "model": model, "config": config_to_dict(cfg), "fingerprint": ENCODER_FP,
                           "complete": True})
    return path


# Not the shared tiny world: brute force needs scenes longer than T = 4 (6 frames) and a cheap 64 x 64 grid.
@pytest.fixture(scope="module")
def upstream(tmp_path_factory: pytest.TempPathFactory) -> dict:
    from pipelines.stages.ingest import run_ingest
    from pipelines.synth.writer import generate

    cfg = cv_config()
    root = tmp_path_factory.mktemp("cv")
    generate(root / "data", cfg.synth, StageRun("synth", quiet=True))
    run_ingest(root / "data", cfg.synth.version, None, str(root / "ingest.zarr"), cfg, StageRun("ingest", quiet=True))
    ingest = str(root / "ingest.zarr")
    return {"root": root, "cfg": cfg, "ingest": ingest, "features": write_features(root / "features.zarr", ingest, cfg),
            "checkpoint": write_checkpoint(root / "encoder.pt", cfg)}


class Recorder(StageRun):
    """A quiet StageRun that keeps what the stage says."""

    def __init__(self) -> None:
        super().__init__("costvolume", quiet=True)
        self.said: list[str] = []

    def say(self, message: str) -> None:
        self.said.append(message)


def build(up: dict, out: Path, frames: int, mode: str = "new", run: StageRun | None = None, **kw) -> dict:
    return cv.run_costvolume(up["features"], up["ingest"], up["checkpoint"], frames, str(out), cfg=up["cfg"],
                             run=run or StageRun("costvolume", quiet=True), mode=mode, device="cpu", **kw)


@pytest.fixture(scope="module")
def volumes(upstream: dict) -> dict:
    """Complete dense stores for T = 0, 2, 4, 16 (scenes of 6 rows: T = 16 is longer than every scene)."""
    return {t: (build(upstream, upstream["root"] / f"cv-{t}.zarr", t, layout="dense"),
                open_store(upstream["root"] / f"cv-{t}.zarr")) for t in (0, 2, 4, 16)}


@pytest.fixture(scope="module")
def compact(upstream: dict) -> dict:
    """Complete shared-layout stores for T = 0, 2, 16."""
    return {t: (build(upstream, upstream["root"] / f"cvf-{t}.zarr", t), open_store(upstream["root"] / f"cvf-{t}.zarr"))
            for t in (0, 2, 16)}


# ----------------------------------------------------------------------------- brute force
def frame_map(up: dict, row: int) -> np.ndarray:
    """One frame's BEV map ``[C, H, W]``, lifted on its own."""
    f, s, m = open_store(up["features"]), open_store(up["ingest"])["samples"], up["cfg"].model
    as_t = lambda a: torch.as_tensor(np.asarray(a[row:row + 1], dtype=np.float32))  # noqa: E731
    plan = plan_splat(as_t(s["cam2bev"]), as_t(s["cam_intrinsic"]), as_t(f["frames/ida"]), image_size=IMAGE,
                      feat_size=FEAT,
                      depths=depth_bin_centres(m.depth_min, m.depth_max, m.depth_step), grid=up["cfg"].grid,
                      z_range=(m.z_min, m.z_max))
    layers = random_layers(m.context_channels)
    with torch.no_grad():
        return layers(splat(as_t(f["frames/depth"]), as_t(f["frames/context"]), plan))[0].numpy()


def brute_force(up: dict, row: int, frames: int, maps: dict) -> tuple[np.ndarray, np.ndarray, int]:
    """Volume ``[T+1, C, H, W]``, ages ``[T+1]`` and real history of one sample, following ``prev`` pointers."""
    s = open_store(up["ingest"])["samples"]
    prev, t, e = np.asarray(s["prev"][:]), np.asarray(s["timestamp"][:]), np.asarray(s["lidar_ego2global"][:])
    grid = up["cfg"].grid
    vol, ages, src, real = [maps[row]], [0.0], row, 0
    for _ in range(frames):
        if prev[src] >= 0:
            src, real = int(prev[src]), real + 1
        m = invert_transform(e[src]) @ e[row]
        vol.append(bilinear_reference(maps[src], m, grid))
        ages.append((t[row] - t[src]) / 1e6)
    return np.stack(vol), np.array(ages), real


@pytest.fixture(scope="module")
def maps(upstream: dict) -> dict:
    n = int(open_store(upstream["ingest"]).attrs["num_samples"])
    return {r: frame_map(upstream, r) for r in range(n)}


@pytest.mark.parametrize("frames", [0, 2, 16])
def test_ring_buffer_equals_brute_force(upstream: dict, volumes: dict, maps: dict, frames: int) -> None:
    report, g = volumes[frames]
    s = open_store(upstream["ingest"])["samples"]
    n, grid, c = len(maps), upstream["cfg"].grid, upstream["cfg"].model.context_channels
    assert report["samples"] == n and state(upstream["root"] / f"cv-{frames}.zarr") is True
    assert g["volume"].shape == (n, frames + 1, c, grid.ny, grid.nx) and g["volume"].dtype == np.float16
    assert g["volume"].chunks == (1, frames + 1, c, grid.ny, grid.nx)
    assert g["rows"][:].tolist() == list(range(n)) and bool(np.all(g["done"][:]))
    assert g.attrs["frames"] == frames and g.attrs["C"] == c and g.attrs["upstream"]["encoder"]["fingerprint"] == \
        ENCODER_FP
    assert len(set(np.asarray(s["scene"][:]).tolist())) == 2
    for row in range(n):
        want, ages, real = brute_force(upstream, row, frames, maps)
        got = np.asarray(g["volume"][row], dtype=np.float32)
        np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3 * np.abs(want).max())
        np.testing.assert_allclose(g["ages"][row], ages, atol=1e-6)
        assert g["history"][row] == real
    assert np.abs(np.asarray(g["volume"][n - 1], np.float32)).max() > 0.1     # not vacuous


def test_long_volume_starts_with_the_short_one(volumes: dict) -> None:
    (_, g4), (_, g16) = volumes[4], volumes[16]
    np.testing.assert_array_equal(g16["volume"][:, :5], g4["volume"][:])
    np.testing.assert_array_equal(g16["ages"][:, :5], g4["ages"][:])
    np.testing.assert_array_equal(np.minimum(g16["history"][:], 4), g4["history"][:])
    assert int(g16["history"][:].max()) == 5 and np.all(g16["ages"][5, 5:] > 0)     # scene 0's last sample


@pytest.mark.parametrize("frames", [0, 2, 16])
def test_shared_layout_assembles_the_dense_volume_bit_for_bit(upstream: dict, volumes: dict, compact: dict,
                                                               frames: int) -> None:
    (_, dense), (report, g) = volumes[frames], compact[frames]
    n, grid, c = dense["rows"].shape[0], upstream["cfg"].grid, upstream["cfg"].model.context_channels
    assert report["layout"] == "shared" and g.attrs["layout"] == "shared" and "volume" not in g
    assert g["maps"].shape == (n, c, grid.ny, grid.nx) and g["maps"].chunks == (1, c, grid.ny, grid.nx)
    assert g["slots"].shape == (n, frames + 1) and g["transforms"].shape == (n, frames, 4, 4)
    reader = HistoryReader(g, grid)
    for row in range(n):                                          # scene starts (rows 0 and 6) included
        assert np.array_equal(reader.volume(row).numpy(), dense["volume"][row]), row
    for name in ("ages", "history", "rows", "done"):
        np.testing.assert_array_equal(g[name][:], dense[name][:])
    assert HistoryReader(dense, grid).layout == "dense"
    assert g["maps"].nbytes * (frames + 1) == dense["volume"].nbytes              # one map per sample, not T+1
    assert stored_bytes(g) < stored_bytes(dense) or frames == 0


def test_the_reader_keeps_decoded_maps_within_its_budget(compact: dict, upstream: dict) -> None:
    g, grid = compact[16][1], upstream["cfg"].grid
    one = int(np.asarray(g["maps"][0]).nbytes)
    reader = HistoryReader(g, grid, cache_bytes=3 * one)
    want = HistoryReader(g, grid).volume(11)
    for row in (11, 10, 9, 11):                                   # 6 maps each (rows 6..11 of scene 1)
        assert torch.equal(reader.volume(row), HistoryReader(g, grid, cache_bytes=0).volume(row))
    assert len(reader._maps._maps) == 6 and list(reader._maps._maps)[-1] == 6      # a sample's maps stay
    reader.volume(1)                                              # scene 0: rows 0 and 1 in, LRU rows out
    assert reader._maps.bytes == 3 * one and sorted(reader._maps._maps) == [0, 1, 6]
    assert torch.equal(reader.volume(11), want)


# ----------------------------------------------------------------------------- resume, shards, refusals
@pytest.mark.parametrize("layout", ["dense", "shared"])
def test_interrupted_run_resumes_to_the_same_store(upstream: dict, volumes: dict, compact: dict, layout: str,
                                                   monkeypatch, tmp_path: Path) -> None:
    out, write, k = tmp_path / "cv.zarr", hs.write_row, 8          # scene 0 is rows 0-5, scene 1 rows 6-11

    def flaky(group, name, row, data):
        if row >= k:
            raise RuntimeError("disk went away")
        write(group, name, row, data)

    monkeypatch.setattr(hs, "WRITERS", 2)
    monkeypatch.setattr(hs, "write_row", flaky)
    with pytest.raises(RuntimeError, match="disk went away"):
        build(upstream, out, 2, layout=layout)
    assert state(out) is False and np.flatnonzero(open_store(out)["done"][:]).tolist() == list(range(k))
    lifted: list[int] = []
    scene_maps = cv.scene_maps
    monkeypatch.setattr(hs, "write_row", write)
    monkeypatch.setattr(cv, "scene_maps", lambda lifter, f, i, start, stop, run: lifted.append(start) or
                        scene_maps(lifter, f, i, start, stop, run))
    with pytest.raises(StageError, match="layout differs"):
        build(upstream, out, 2, mode="resume", layout="shared" if layout == "dense" else "dense")
    run = Recorder()
    report = build(upstream, out, 2, mode="resume", run=run, layout=layout)
    mb = "0.2" if layout == "dense" else "0.1"                      # (3 or 1) x 8 x 64 x 64 float16
    assert report["samples"] == 12 - k and state(out) is True
    assert lifted == ([6] if layout == "dense" else [k])            # dense: the scene from its start; shared: the rows
    assert run.said == [f"12 samples x {mb} MB = 0.0 GB ({layout} layout) ({12 - k} to write)"]
    ref, got = (volumes if layout == "dense" else compact)[2][1], open_store(out)
    for name in ("volume" if layout == "dense" else "maps", "ages", "history", "rows", "done"):
        np.testing.assert_array_equal(got[name][:], ref[name][:])
    assert got.attrs["fingerprint"] == ref.attrs["fingerprint"]


@pytest.mark.parametrize("layout", ["dense", "shared"])
def test_shards_write_disjoint_scenes_and_finalise(upstream: dict, volumes: dict, compact: dict, layout: str,
                                                   tmp_path: Path) -> None:
    out = tmp_path / "cv.zarr"
    build(upstream, out, 2, shard=(1, 2), layout=layout)
    assert state(out) is False and open_store(out)["done"][:].tolist() == [False] * 6 + [True] * 6
    with pytest.raises(StageError, match="6 of 12 samples"):
        hs.finalize_history_store(str(out))
    build(upstream, out, 2, mode="shard", shard=(0, 2), layout=layout)
    assert state(out) is True  # the shard finishing last marks the store complete
    fp = open_store(out).attrs["fingerprint"]
    assert hs.finalize_history_store(str(out)) == fp  # idempotent: two shards finishing together both finalise
    name, ref = ("volume", volumes) if layout == "dense" else ("maps", compact)
    np.testing.assert_array_equal(open_store(out)[name][:], ref[2][1][name][:])
    assert fp == ref[2][1].attrs["fingerprint"]
    with pytest.raises(StageError, match="--shard 2/2"):
        build(upstream, tmp_path / "bad.zarr", 2, shard=(2, 2), layout=layout)
    assert state(tmp_path / "bad.zarr") is None


def test_refuses_mismatched_or_incomplete_upstream(upstream: dict, volumes: dict, tmp_path: Path) -> None:
    cfg = upstream["cfg"]
    other_ingest = open_store(write_features(tmp_path / "f1.zarr", upstream["ingest"], cfg), mode="r+")
    other_ingest.attrs["upstream"] = {**other_ingest.attrs["upstream"], "ingest": {"fingerprint": "0000"}}
    cases = {
        "ingest fingerprint": dict(features=str(tmp_path / "f1.zarr")),
        "encoder fingerprint": dict(features=write_features(tmp_path / "f2.zarr", upstream["ingest"], cfg, "enc-x")),
        "checkpoint stage": dict(checkpoint=write_checkpoint(tmp_path / "head.pt", cfg, stage="head")),
    }
    g = create_store(tmp_path / "f3.zarr", "features", {}, {})
    cases["incomplete"] = dict(features=str(tmp_path / "f3.zarr"))
    expect = {"ingest fingerprint": "sfcli features", "encoder fingerprint": "sfcli features",
              "checkpoint stage": "sfcli train --stage encoder", "incomplete": "sfcli features --resume"}
    assert g.attrs["complete"] is False
    for name, change in cases.items():
        up = {**upstream, **change}
        with pytest.raises(StageError) as err:
            build(up, tmp_path / f"{name}.zarr", 2)
        assert expect[name] in str(err.value) and "\n" not in str(err.value), (name, str(err.value))
        assert state(tmp_path / f"{name}.zarr") is None, name
    other = replace_section(cfg, "model", z_max=2.0)
    with pytest.raises(StageError, match=r"\[model\] z_max"):
        build({**upstream, "cfg": other}, tmp_path / "cfg.zarr", 2)
    with pytest.raises(StageError, match="--frames 4 --layout dense --overwrite"):
        build(upstream, upstream["root"] / "cv-2.zarr", 4, mode="resume", layout="dense")
    with pytest.raises(StageError, match="--layout sparse: must be one of shared, dense"):
        build(upstream, tmp_path / "sparse.zarr", 2, layout="sparse")
    assert state(tmp_path / "sparse.zarr") is None


def test_inspect_names_the_layout(upstream: dict, volumes: dict, compact: dict, capsys) -> None:
    from pipelines.stages.inspection import describe, print_description

    assert describe(str(upstream["root"] / "cvf-2.zarr"))["history"] == "T = 2, shared layout"
    info = describe(str(upstream["root"] / "cv-16.zarr"))
    print_description(info)
    assert info["history"] == "T = 16, dense layout" and "T = 16, dense layout" in capsys.readouterr().out
    assert describe(upstream["ingest"])["history"] is None


@pytest.mark.parametrize("train", [False, True])
def test_phase2_reads_both_layouts_alike(upstream: dict, volumes: dict, compact: dict, train: bool) -> None:
    from pipelines.data.history_store import VolumeDataset, collate_volumes

    rows, cfg = np.arange(12), upstream["cfg"]
    dense, shared = (VolumeDataset(str(upstream["root"] / name), upstream["ingest"], rows, cfg, train=train, seed=3)
                     for name in ("cv-16.zarr", "cvf-16.zarr"))
    a, b = (collate_volumes([ds[(i, 1)] for i in range(12)]) for ds in (dense, shared))
    assert a["volume"].dtype == torch.float32 and a["volume"].shape[1] == 17
    assert torch.equal(a["volume"], b["volume"]) and torch.equal(a["ages"], b["ages"])
    assert all(np.array_equal(x[k], y[k]) for x, y in zip(a["boxes"], b["boxes"]) for k in x)
