"""The phase-1 model (docs/DESIGN.md section 3): images -> depth + context -> BEV -> per-frame BEV layers -> head.

``EncoderModel`` is what ``sfcli train --stage encoder`` trains and what its checkpoint holds. Its
submodules keep fixed names that later stages load by prefix: ``encoder.*`` (backbone, neck, depth net,
stereo), ``bev_layers.*`` (per-frame BEV layers, used by ``costvolume``), ``bev_encoder.*`` and
``head.*`` (the single-frame detector; the head's weights can initialise phase 2).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pipelines.core.config import Config, TrainConfig
from pipelines.core.distributed import mean_denominator
from pipelines.core.geometry import BevGrid
from pipelines.core.precision import at_least_float32, full_precision
from pipelines.model.bev import BevEncoder, FrameBevLayers
from pipelines.model.depthnet import DepthEncoder, EncoderOutput
from pipelines.model.head import CenterPointHead, build_targets, centerpoint_loss
from pipelines.model.splat import depth_bin_index, plan_splat, splat
from pipelines.model.stereo import PrevFrame

STRIDE = 16


def bev_to_frame(depth_probs: Tensor, context: Tensor, cam2bev: Tensor, intrinsics: Tensor, ida: Tensor,
                 *, image_size: tuple[int, int], depths: Tensor, grid: BevGrid, z_range: tuple[float, float]) -> Tensor:
    """Lift-splat one frame per sample: probs ``B x N x D x h x w``, context ``B x N x C x h x w`` ->
    ``B x C x H x W``."""
    plan = plan_splat(cam2bev, intrinsics, ida, image_size=image_size, feat_size=depth_probs.shape[-2:], depths=depths,
                      grid=grid, z_range=z_range)
    return splat(depth_probs, context, plan)


class EncoderModel(nn.Module):
    """Single-frame detector with short-term stereo: the phase-1 network.

    ``pretrained``: the backbone starts from ``[model] backbone_weights`` (phase 1's start); off, as whenever a
    checkpoint's weights follow, that file is never read (:class:`pipelines.model.depthnet.DepthEncoder`).
    """

    def __init__(self, cfg: Config, *, pretrained: bool = False):
        super().__init__()
        m = cfg.model
        self.cfg, self.grid = cfg, cfg.grid
        self.build_image_side(cfg, pretrained=pretrained)
        self.bev_encoder = BevEncoder(m.context_channels, widths=tuple(m.bev_widths), strides=tuple(m.bev_strides),
                                      out_ch=m.bev_out_channels)
        self.head = CenterPointHead(m.bev_out_channels, share_ch=m.head_channels, head_ch=m.head_channels)

    def build_image_side(self, cfg: Config, *, pretrained: bool) -> None:
        """The modules up to the per-frame BEV map: ``encoder`` (backbone, neck, depth net, stereo), ``bev_layers``
        (the end-to-end phase 2 builds them too)."""
        self.encoder = DepthEncoder(cfg.model, pretrained=pretrained)
        self.bev_layers = FrameBevLayers(cfg.model.context_channels)
        self.z_range = (cfg.model.z_min, cfg.model.z_max)

    @property
    def depths(self) -> Tensor:
        return self.encoder.depths

    def encode(self, batch: dict) -> EncoderOutput:
        """Depth logits and context of the current frame, stereo-matched against the previous one."""
        images = batch["images"]  # B x 2 x N x 3 x H x W (current, previous)
        prev = None
        if self.encoder.stereo is not None:
            with torch.no_grad():
                match = self.encoder.matching_features(images[:, 1])
            prev = PrevFrame(match, batch["prev_intrinsics"], batch["ida"], batch["curr2prev"])
        return self.encoder(images[:, 0], batch["intrinsics"], batch["sensor2ego"], batch["ida"], prev)

    def frame_bev(self, out: EncoderOutput, batch: dict) -> Tensor:
        """Per-frame BEV map after the BEV layers: ``B x C x H x W``."""
        probs = out.depth_logits.softmax(2)
        bev = bev_to_frame(probs, out.context, batch["cam2bev"], batch["intrinsics"], batch["ida"],
                           image_size=tuple(batch["images"].shape[-2:]), depths=self.depths, grid=self.grid,
                           z_range=self.z_range)
        return self.bev_layers(bev)

    def forward(self, batch: dict, *, depth_only: bool = False) -> Phase1Output:
        """Head predictions per task and the depth logits; ``depth_only``: depth logits alone (the splat, BEV
        networks and head are skipped). Losses call the model, not its parts, so that DistributedDataParallel sees
        every pass."""
        out = self.encode(batch)
        if depth_only:
            return Phase1Output([], out.depth_logits)
        return Phase1Output(self.head(self.bev_encoder(self.frame_bev(out, batch))), out.depth_logits)


class Phase1Output(NamedTuple):
    """What :meth:`EncoderModel.forward` gives the losses."""

    preds: list[dict[str, Tensor]]  # per task group: the head's maps B x n x H x W ([] with depth_only)
    depth_logits: Tensor            # B x N x D x h x w


@full_precision
def depth_loss(depth_logits: Tensor, depth_target: Tensor, depths_cfg: tuple[float, float, float]) -> Tensor:
    """BCE of softmax depth against one-hot LiDAR bins, averaged over cells with a target (the whole batch's,
    under several ranks).

    depth_logits ``B x N x D x h x w``, depth_target ``B x N x h x w`` metres (0 = no LiDAR point).
    """
    idx = depth_bin_index(depth_target, *depths_cfg)  # B x N x h x w, -1 outside
    valid = idx >= 0
    denominator = mean_denominator(valid.sum(), minimum=1.0)  # every rank reduces, with targets or not
    if not valid.any():
        return depth_logits.sum() * 0.0
    probs = depth_logits.softmax(2).permute(0, 1, 3, 4, 2)[valid]  # V x D
    onehot = F.one_hot(idx[valid], probs.shape[-1]).float()
    with torch.autocast(device_type=probs.device.type, enabled=False):
        probs = at_least_float32(probs)
        bce = F.binary_cross_entropy(probs.clamp(1e-6, 1 - 1e-6), onehot.to(probs.dtype), reduction="none").sum(-1)
    return bce.sum() / denominator


def depth_warmup_loss(model: EncoderModel, batch: dict) -> tuple[Tensor, dict[str, float]]:
    """The depth BCE alone (weighted as in :func:`phase1_loss`): the steps of ``[train_encoder] depth_warmup``."""
    cfg = model.cfg
    depth_logits = model(batch, depth_only=True).depth_logits
    d = depth_loss(depth_logits, batch["depth"], (cfg.model.depth_min, cfg.model.depth_max, cfg.model.depth_step))
    return cfg.train_encoder.depth_weight * d, {"loss_depth": float(d.detach())}


def phase1_loss(model: EncoderModel, batch: dict) -> tuple[Tensor, dict[str, float]]:
    """Depth BCE (weighted) + CenterPoint detection loss (velocity weight from ``[train_encoder]``)."""
    return detection_and_depth(model(batch), batch, model.cfg, model.cfg.train_encoder, model.grid)


def detection_and_depth(out: Phase1Output, batch: dict, cfg: Config, t: TrainConfig,
                        grid: BevGrid) -> tuple[Tensor, dict[str, float]]:
    """CenterPoint loss (``t``'s velocity weight) + ``t.depth_weight`` x depth BCE of a model's output."""
    targets = build_targets(batch["boxes"], grid, max_objs=cfg.data.max_boxes, device=out.depth_logits.device)
    det = centerpoint_loss(out.preds, targets, vel_weight=t.velocity_weight)
    d = depth_loss(out.depth_logits, batch["depth"], (cfg.model.depth_min, cfg.model.depth_max, cfg.model.depth_step))
    total = det["total"] + t.depth_weight * d
    logs = {"loss_depth": float(d.detach()), "loss_heatmap": float(det["heatmap"].detach()),
            "loss_bbox": float(det["bbox"].detach())}
    return total, logs
