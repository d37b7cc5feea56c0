"""Helpers and fixtures shared by the test files (helpers imported as ``from conftest import ...``; pytest puts
``tests/`` on the path).

The session builds ONE tiny world (``tiny_world``: synth -> ingest of ``configs/tiny.toml``'s world) and ONE tiny
pipeline on it (``tiny_pipeline``: train --stage encoder -> features -> costvolume T = 2 -> phase 2 ``fusion.pt``),
with the demo's own stage list (``pipelines.stages.demo``) and ``small_config`` of tiny.toml. Both are read-only:
a test that writes (overwrite, resume, kill, shards, a corrupted chunk) copies what it needs into its own
``tmp_path`` or writes new outputs there; the session fails at teardown (and the pipeline at set-up) if a file under
the shared folder was added, changed or removed.
"""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pipelines.core import stores
from pipelines.core.config import Config, config_to_toml, load_config
from pipelines.core.geometry import BevGrid
from pipelines.stages.demo import Workdir, detector_steps, run_steps, upstream_steps


def _share_the_cores() -> None:
    """Under pytest-xdist (pyproject's addopts) the workers share the cores: each worker, and every process it starts
    (``OMP_NUM_THREADS`` is inherited), computes on ``cores // workers`` threads. Oversubscribed OpenMP threads spin
    against each other: with 2 workers of 2 threads on 2 cores a tiny phase 2 ran 3-4x slower than alone."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        threads = max(1, (os.cpu_count() or 1) // workers)
        os.environ["OMP_NUM_THREADS"] = str(threads)
        torch.set_num_threads(threads)


_share_the_cores()
REPO = Path(__file__).resolve().parents[1]
TINY_TOML = REPO / "configs" / "tiny.toml"
FRAMES = 2  # history frames of the shared costvolume and fusion checkpoint


def sfcli(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m sfcli ARGS`` in a subprocess, output captured."""
    return subprocess.run([sys.executable, "-m", "sfcli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


def sfcli_here(*args: str) -> subprocess.CompletedProcess:
    """``sfcli ARGS`` in this process (typer's runner), as a CompletedProcess: for refusals, which need no process
    of their own (each ``python -m sfcli`` spends ~3 s importing torch)."""
    from typer.testing import CliRunner

    from sfcli.cli import app

    result = CliRunner().invoke(app, list(args))
    return subprocess.CompletedProcess(list(args), result.exit_code, result.stdout, result.stderr)


# ``python -c`` prelude: importing torch, pipelines or sfcli fails, as on a machine with only sfcli-runtime installed.
WITHOUT_TORCH = """
import importlib.abc, sys
class Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "pipelines", "sfcli"):
            raise ImportError(f"{name} is blocked: the runtime must run without it")
sys.meta_path.insert(0, Blocked())
from sfcli_runtime.cli import main
main(sys.argv[1:])
"""


def runtime_command(*args: str) -> list[str]:
    """The command line of ``sfcli-runtime ARGS`` in a Python where torch, pipelines and sfcli cannot be imported."""
    return [sys.executable, "-c", WITHOUT_TORCH, *args]


def sfcli_runtime(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``sfcli-runtime ARGS`` without torch (:func:`runtime_command`), output captured."""
    return subprocess.run(runtime_command(*args), capture_output=True, text=True, timeout=timeout)


def one_line_error(result, *needles: str) -> str:
    """A refusal: exit code 2, one line on stderr naming every one of ``needles``, no traceback.

    ``result`` is a ``subprocess.CompletedProcess`` or a typer ``CliRunner`` result."""
    code = result.returncode if hasattr(result, "returncode") else result.exit_code
    assert code == 2, (code, result.stderr)
    assert "Traceback" not in result.stderr
    lines = [ln for ln in result.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def assert_same_stores(a: str, b: str) -> None:
    """Every array (top level and ``frames/``) and the fingerprint of store ``a`` equal those of store ``b``."""
    ga, gb = stores.open_store(a), stores.open_store(b)
    names = [n for n, _ in ga.arrays()] + ([f"frames/{n}" for n, _ in ga["frames"].arrays()] if "frames" in ga else [])
    assert len(names) >= 4
    for name in names:
        np.testing.assert_array_equal(np.asarray(ga[name][:]), np.asarray(gb[name][:]), err_msg=name)
    assert ga.attrs["fingerprint"] == gb.attrs["fingerprint"]


# ----------------------------------------------------------------------------- the shared tiny world and pipeline
def randomised(model: torch.nn.Module) -> torch.nn.Module:
    """Every float tensor (BN statistics included) drawn in [0.5, 1.5), so copied weights are not defaults."""
    torch.manual_seed(0)
    for p in model.state_dict().values():
        if p.is_floating_point():
            p.copy_(torch.rand_like(p) + 0.5)
    return model


def small_sizes(base: Config) -> Config:
    """``base`` (tiny.toml) with small images (32 x 96) and a coarser BEV grid (1.6 m cells, 64 x 64): a few times
    cheaper to train on a CPU than tiny.toml's 64 x 160 images and 128 x 128 grid."""
    return dataclasses.replace(base, data=dataclasses.replace(base.data, image_size=(32, 96)),
                               grid=dataclasses.replace(base.grid, cell=1.6))


def small_config(base: Config) -> Config:
    """``base`` (tiny.toml) with small_sizes and short trainings (phase 1 checkpoints every 2 steps). The synth world
    is left alone, so it renders the same world as tiny.toml."""
    cfg = small_sizes(base)
    return dataclasses.replace(
        cfg, train_encoder=dataclasses.replace(cfg.train_encoder, steps=4, batch_size=1, checkpoint_every=2),
        train_fusion=dataclasses.replace(cfg.train_fusion, steps=2, batch_size=1))


@dataclasses.dataclass(frozen=True)
class TinyWorld:
    """tiny.toml's synthetic world (2 scenes x 4 keyframes, one per split), generated and ingested (read-only)."""

    root: Path      # the demo's work directory (``pipelines.stages.demo.Workdir`` layout)
    cfg: Config     # small_config(tiny.toml): what every shared stage ran with
    config: Path    # ``cfg`` as TOML, for the CLI's ``-c``
    data: Path      # the synthetic nuScenes dataroot
    ingest: str     # ingest.zarr


@dataclasses.dataclass(frozen=True)
class TinyPipeline(TinyWorld):
    """``TinyWorld`` plus phase 1, features, a costvolume of ``frames`` history frames and phase 2 (read-only)."""

    encoder: Path   # encoder.pt
    features: str   # features.zarr
    cv: str         # costvolume-<frames>.zarr (frames layout)
    fusion: Path    # fusion.pt (phase 2, initialised from the encoder as in the demo)
    frames: int


def _files(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")
            if p.is_file()}


class _ReadOnly:
    """What the shared folder held after its last build; ``check`` fails naming what a test added, changed or
    removed since."""

    def __init__(self, root: Path) -> None:
        self.root, self.files = root, _files(root)

    def check(self) -> None:
        now = _files(self.root)
        touched = sorted(k for k in now.keys() | self.files.keys() if now.get(k) != self.files.get(k))
        assert not touched, f"tests wrote into the shared tiny world {self.root} (read-only): {touched[:20]}"

    def retake(self) -> None:
        self.files = _files(self.root)


def _run_demo_steps(steps) -> None:
    """The demo's steps run on device ``auto``; here that must be the CPU even where a GPU is present, as the tests
    compare the shared outputs with ``--device cpu`` runs."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch.cuda, "is_available", lambda: False)
        run_steps(steps, quiet=True)


@pytest.fixture(scope="session")
def _tiny_workdir(tmp_path_factory: pytest.TempPathFactory):
    base = load_config(TINY_TOML)
    cfg = small_config(base)
    assert cfg.synth == base.synth and cfg.ingest == base.ingest  # the world of every module on tiny.toml
    root = tmp_path_factory.mktemp("tiny")
    (root / "small.toml").write_text(config_to_toml(cfg))
    return Workdir(root, root), cfg


@pytest.fixture(scope="session")
def _tiny_guard(_tiny_workdir):
    w, cfg = _tiny_workdir
    _run_demo_steps(upstream_steps(w, cfg)[:2])  # synth, ingest
    guard = _ReadOnly(w.root)
    yield guard
    guard.check()


@pytest.fixture(scope="session")
def tiny_world(_tiny_workdir, _tiny_guard) -> TinyWorld:
    """synth -> ingest of tiny.toml's world, with the demo's steps (read-only)."""
    w, cfg = _tiny_workdir
    assert stores.state(w.ingest) is True
    return TinyWorld(root=w.root, cfg=cfg, config=w.root / "small.toml", data=w.data, ingest=w.ingest)


@pytest.fixture(scope="session")
def tiny_pipeline(_tiny_workdir, _tiny_guard, tiny_world) -> TinyPipeline:
    """``tiny_world`` -> train --stage encoder -> features -> costvolume (T = 2) -> phase 2, with the demo's steps
    (``upstream_steps`` + ``detector_steps``: synth and ingest are reused) (read-only)."""
    w, cfg = _tiny_workdir
    fusion = w.root / "fusion.pt"
    _tiny_guard.check()  # no test before this one wrote into the world
    _run_demo_steps(upstream_steps(w, cfg) + detector_steps(w, cfg, FRAMES, fusion))
    _tiny_guard.retake()
    for store in (w.ingest, w.features, w.costvolume(FRAMES)):
        assert stores.state(store) is True, store
    world = {f.name: getattr(tiny_world, f.name) for f in dataclasses.fields(TinyWorld)}
    return TinyPipeline(**world, encoder=w.encoder, features=w.features,
                        cv=w.costvolume(FRAMES), fusion=fusion, frames=FRAMES)


@pytest.fixture(scope="session")
def cli() -> CliRunner:
    """typer's in-process runner of ``sfcli``."""
    return CliRunner()


# ----------------------------------------------------------------------------- geometry only tests use

def project_points(intrinsic: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``[..., 3]`` (z forward) -> pixels ``[..., 2]`` (u right, v down) and depth ``[...]``.

    Depth is the camera z coordinate; pixels of points with z <= 0 are meaningless (mask on depth).
    """
    p = np.asarray(points_cam, dtype=np.float64)
    depth = p[..., 2]
    uvw = np.einsum("ij,...j->...i", np.asarray(intrinsic, dtype=np.float64), p)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / depth[..., None]
    return uv, depth


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles -> (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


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
