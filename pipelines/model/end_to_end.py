"""The end-to-end phase 2 (``[train_fusion] encoder = "trained"``, docs/DESIGN.md 3.2): the reference's phase 2.

``EndToEndDetector`` runs the current keyframe from its images through phase 1's image side (backbone, neck, depth
net, stereo against the previous keyframe, lift-splat, per-frame BEV layers) and fuses that map with the T previous
maps read from the history store (no gradient: the reference detaches its history too), then the phase-2 BEV
encoder and head. Its parameter names are the union of :class:`~pipelines.model.encoder.EncoderModel`'s image side
(``encoder.*``, ``bev_layers.*``) and :class:`~pipelines.model.fusion.FusionDetector`'s (``fusion.*``,
``bev_encoder.*``, ``head.*``), so its weights split into a fine-tuned encoder checkpoint and a fusion checkpoint
by prefix (:func:`split_weights`).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from pipelines.core.config import Config
from pipelines.model.encoder import EncoderModel, Phase1Output, detection_and_depth
from pipelines.model.fusion import detector_parts

IMAGE_SIDE = ("encoder.", "bev_layers.")              # the weights a fine-tuned encoder checkpoint takes
FUSION_SIDE = ("fusion.", "bev_encoder.", "head.")    # a FusionDetector's


class EndToEndDetector(EncoderModel):
    """Phase 1's image side + history fusion + the phase-2 BEV encoder and head."""

    def __init__(self, cfg: Config, frames: int):
        nn.Module.__init__(self)
        self.cfg, self.grid, self.frames = cfg, cfg.grid, frames
        self.build_image_side(cfg, pretrained=False)  # the phase-1 checkpoint's weights follow
        self.fusion, self.bev_encoder, self.head = detector_parts(cfg, frames)

    def forward(self, batch: dict) -> Phase1Output:  # type: ignore[override]  # no depth-only pass in phase 2
        """Head maps per task and the current frame's depth logits ``B x N x D x h x w``; ``batch['history']``
        ``B x T x C x H x W`` (already in the augmented current BEV frame), ``batch['ages']`` ``B x (T+1)``."""
        out = self.encode(batch)
        current = self.frame_bev(out, batch)  # B x C x H x W
        volume = torch.cat([current[:, None], batch["history"].to(current.dtype)], 1)  # B x (T+1) x C x H x W
        fused = self.fusion(volume, batch["ages"])
        return Phase1Output(self.head(self.bev_encoder(fused)), out.depth_logits)


def end_to_end_loss(model: EndToEndDetector, batch: dict) -> tuple[Tensor, dict[str, float]]:
    """Phase 1's loss on the fused detector: CenterPoint + depth BCE, weighted by ``[train_fusion]``."""
    return detection_and_depth(model(batch), batch, model.cfg, model.cfg.train_fusion, model.grid)


def split_weights(state: dict[str, Tensor], prefixes: tuple[str, ...]) -> dict[str, Tensor]:
    """The tensors of ``state`` whose names start with one of ``prefixes``."""
    return {k: v for k, v in state.items() if k.startswith(prefixes)}
