"""Geometry on torch tensors, kept apart from :mod:`pipelines.core.geometry` (numpy only), so modules that need
no torch (the synthetic world's renderer and its worker processes) do not import it."""
from __future__ import annotations

import torch


def curr2prev_transforms(ego2global_curr: torch.Tensor, sensor2ego_curr: torch.Tensor,
                         ego2global_prev: torch.Tensor, sensor2ego_prev: torch.Tensor) -> torch.Tensor:
    """``cam_curr n -> cam_prev m`` for every pair ``[B, N, M, 4, 4]`` from per-camera ego poses ``[B, N|M, 4, 4]``.

    ``inv(ego2global_prev[m] @ sensor2ego_prev[m]) @ ego2global_curr[n] @ sensor2ego_curr[n]``, computed in
    float64, returned in the default dtype.
    """
    curr2global = ego2global_curr.double() @ sensor2ego_curr.double()  # B x N x 4 x 4
    global2prev = torch.linalg.inv(ego2global_prev.double() @ sensor2ego_prev.double())  # B x M x 4 x 4
    return (global2prev[:, None] @ curr2global[:, :, None]).to(torch.get_default_dtype())
