"""Helpers shared by the test files (imported as ``from conftest import ...``; pytest puts ``tests/`` on the path)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from pipelines.core import stores
from pipelines.core.geometry import BevGrid

REPO = Path(__file__).resolve().parents[1]


def sfcli(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m sfcli ARGS`` in a subprocess, output captured."""
    return subprocess.run([sys.executable, "-m", "sfcli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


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
