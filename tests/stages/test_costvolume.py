"""`sfcli costvolume`: the ego-motion warp, the history schedule, ring buffer vs brute force, resume, refusals."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO
from pipelines.core.checkpoint import save_checkpoint
from pipelines.core.config import Config, config_to_dict, load_config, replace_section
from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import BevGrid, apply_transform, invert_transform, make_transform, yaw_to_quat
from pipelines.core.stores import create_store, finalize, open_store, provenance, put, state
from pipelines.model.bev import FrameBevLayers
from pipelines.model.splat import depth_bin_centres, plan_splat, splat
from pipelines.stages import costvolume as cv

IMAGE, FEAT = (64, 128), (4, 8)     # network input and stride-16 feature map
ENCODER_FP = "enc-0123456789ab"


# ----------------------------------------------------------------------------- a numpy bilinear oracle
def bilinear_reference(prev: np.ndarray, m: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Previous map ``[C, H, W]`` seen from the current frame: each current cell centre is carried to the previous
    frame by ``m`` (bev_prev <- bev_curr, z = 0) and the four surrounding previous cell centres are blended."""
    xy = grid.centres()  # H x W x 2
    p = np.einsum("ij,hwj->hwi", m[:2, :2], xy) + m[:2, 3]
    u, v = (p[..., 0] - grid.x_min) / grid.cell - 0.5, (p[..., 1] - grid.y_min) / grid.cell - 0.5
    j0, i0 = np.floor(u).astype(int), np.floor(v).astype(int)
    out = np.zeros_like(prev, dtype=np.float64)
    for di in (0, 1):
        for dj in (0, 1):
            i, j = i0 + di, j0 + dj
            w = (1 - np.abs(u - j)) * (1 - np.abs(v - i))
            ok = (i >= 0) & (i < grid.ny) & (j >= 0) & (j < grid.nx)
            out += np.where(ok, w, 0.0) * prev[:, np.clip(i, 0, grid.ny - 1), np.clip(j, 0, grid.nx - 1)]
    return out


def pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    return make_transform([x, y, 0.0], yaw_to_quat(np.radians(yaw_deg)))


# ----------------------------------------------------------------------------- warping
@pytest.mark.parametrize("motion", [(8.0, -3.2, 0.0), (0.0, 0.0, 25.0), (6.0, 2.5, -30.0)],
                         ids=["translation", "rotation", "both"])
def test_warp_puts_a_world_point_where_the_current_frame_sees_it(motion) -> None:
    grid = BevGrid()
    e_prev = pose(310.0, -42.0, 70.0)
    e_curr = e_prev @ pose(*motion)
    row, col = 41, 90                                         # the bright cell of the previous map
    centre = grid.to_metres(np.array([col + 0.5, row + 0.5]))
    world = apply_transform(e_prev, [centre[0], centre[1], 0.0])
    prev = torch.zeros(1, 3, grid.ny, grid.nx)
    prev[0, :, row, col] = 1.0

    def peak(m: np.ndarray) -> np.ndarray:
        out = cv.warp_bev(prev, m[None], grid)[0, 1]
        return np.array(np.unravel_index(int(out.argmax()), out.shape)) if out.max() > 0.2 else np.array([1e9, 1e9])

    seen = apply_transform(invert_transform(e_curr), world)[:2]
    r, c, inside = grid.cell_index(seen)
    assert inside
    assert np.abs(peak(cv.prev_from_curr(e_prev, e_curr)) - [r, c]).max() <= 1
    assert np.abs(peak(cv.prev_from_curr(e_curr, e_prev)) - [r, c]).max() > 4   # the wrong way round


def test_warp_equals_bilinear_sampling_and_identity_is_exact() -> None:
    grid = BevGrid(-12.8, 12.8, -9.6, 9.6, 0.8)                   # non-square: 24 rows x 32 columns
    gen = torch.Generator().manual_seed(0)
    maps = torch.randn(2, 4, grid.ny, grid.nx, generator=gen)
    ms = np.stack([pose(1.3, -0.7, 12.0), pose(-2.1, 0.4, -40.0)])
    got = cv.warp_bev(maps, ms, grid).numpy()
    for b in range(2):
        np.testing.assert_allclose(got[b], bilinear_reference(maps[b].numpy(), ms[b], grid), atol=1e-4)
    ident = cv.warp_bev(maps, np.stack([np.eye(4)] * 2), grid)
    np.testing.assert_allclose(ident.numpy(), maps.numpy(), atol=1e-5)


# ----------------------------------------------------------------------------- the schedule
def test_schedule_of_short_and_long_scenes() -> None:
    start = np.zeros(11, bool)
    start[[0, 1, 4]] = True                                     # scenes of 1, 3 and 7 rows
    slots = cv.history_slots(start, 4)
    assert slots[0].tolist() == [0] * 5
    assert slots[3].tolist() == [3, 2, 1, 1, 1]
    assert slots[6].tolist() == [6, 5, 4, 4, 4]
    assert slots[10].tolist() == [10, 9, 8, 7, 6]
    assert cv.history_counts(start, 4).tolist() == [0, 0, 1, 2, 0, 1, 2, 3, 4, 4, 4]
    t = np.arange(11, dtype=np.int64) * 500_000 + 10**15
    ages = cv.slot_ages(t, slots)
    np.testing.assert_allclose(ages[3], [0, 0.5, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(ages[10], [0, 0.5, 1.0, 1.5, 2.0])
    assert cv.history_slots(start, 0).tolist() == [[r] for r in range(11)]


# ----------------------------------------------------------------------------- tiny upstream stores
def small_config() -> Config:
    cfg = load_config(REPO / "configs" / "tiny.toml")
    cfg = replace_section(cfg, "synth", scenes=2, val_scenes=1, frames=6, image_scale=0.05, objects=4,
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


@pytest.fixture(scope="module")
def upstream(tmp_path_factory: pytest.TempPathFactory) -> dict:
    from pipelines.stages.ingest import run_ingest
    from pipelines.synth.tables import generate

    cfg = small_config()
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
    """Complete stores for T = 0, 2, 4, 16 (scenes of 6 rows: T = 16 is longer than every scene)."""
    return {t: (build(upstream, upstream["root"] / f"cv-{t}.zarr", t), open_store(upstream["root"] / f"cv-{t}.zarr"))
            for t in (0, 2, 4, 16)}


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


# ----------------------------------------------------------------------------- resume, shards, refusals
def test_interrupted_run_resumes_to_the_same_store(upstream: dict, volumes: dict, monkeypatch, tmp_path: Path) -> None:
    out, write, k = tmp_path / "cv.zarr", cv.write_sample, 8          # scene 0 is rows 0-5, scene 1 rows 6-11

    def flaky(group, row, volume):
        if row >= k:
            raise RuntimeError("disk went away")
        write(group, row, volume)

    monkeypatch.setattr(cv, "WRITERS", 2)
    monkeypatch.setattr(cv, "write_sample", flaky)
    with pytest.raises(RuntimeError, match="disk went away"):
        build(upstream, out, 2)
    assert state(out) is False and np.flatnonzero(open_store(out)["done"][:]).tolist() == list(range(k))
    lifted: list[int] = []
    scene_maps = cv.scene_maps
    monkeypatch.setattr(cv, "write_sample", write)
    monkeypatch.setattr(cv, "scene_maps", lambda lifter, f, i, start, stop, run: lifted.append(start) or
                        scene_maps(lifter, f, i, start, stop, run))
    run = Recorder()
    report = build(upstream, out, 2, mode="resume", run=run)
    assert report["samples"] == 12 - k and lifted == [6] and state(out) is True
    assert run.said == [f"12 samples x 0.2 MB = 0.0 GB ({12 - k} to write)"]   # 3 x 8 x 64 x 64 float16
    ref, got = volumes[2][1], open_store(out)
    for name in ("volume", "ages", "history", "rows", "done"):
        np.testing.assert_array_equal(got[name][:], ref[name][:])
    assert got.attrs["fingerprint"] == ref.attrs["fingerprint"]


def test_shards_write_disjoint_scenes_and_finalise(upstream: dict, volumes: dict, tmp_path: Path) -> None:
    out = tmp_path / "cv.zarr"
    build(upstream, out, 2, shard=(1, 2))
    assert state(out) is False and open_store(out)["done"][:].tolist() == [False] * 6 + [True] * 6
    with pytest.raises(StageError, match="6 of 12 samples"):
        cv.finalize_costvolume(str(out))
    build(upstream, out, 2, mode="shard", shard=(0, 2))
    assert state(out) is True  # the shard finishing last marks the store complete
    fp = open_store(out).attrs["fingerprint"]
    assert cv.finalize_costvolume(str(out)) == fp  # idempotent: two shards finishing together both finalise
    np.testing.assert_array_equal(open_store(out)["volume"][:], volumes[2][1]["volume"][:])
    with pytest.raises(StageError, match="--shard 2/2"):
        build(upstream, tmp_path / "bad.zarr", 2, shard=(2, 2))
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
    with pytest.raises(StageError, match="--frames 4 --overwrite"):
        build(upstream, upstream["root"] / "cv-2.zarr", 4, mode="resume")
