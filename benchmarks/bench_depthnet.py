"""Depth encoder cost: mono only vs temporal stereo with k = 7 Gaussian-spaced hypotheses vs all D bins.

Each variant is the whole per-frame depth path (backbone, neck, depth net, and for stereo the matching
neck, hypotheses, warping into the previous keyframe's six cameras, correlation, cost head, fusion);
the previous keyframe's matching features are given, as they are cached from its own step. Shared
weights are identical across variants. Times are wall and process-CPU medians over ``--repeats``, the
variants interleaved round-robin (see :func:`bench_splat.interleaved_ms`); ``infer`` is a no-grad eval
forward, ``train`` a train-mode forward + backward.

    python benchmarks/bench_depthnet.py [--device cuda] [--repeats 5] [--paper] [--threads 2] [--no-train] [--out JSON]

Default: a small CPU config (ResNet-18, every later width halved: a 4 x 64 neck, a 128-wide depth net, 40 context
channels, 32 matching channels, the 16 -> 8 cost net; 128 x 352 input, 112 bins, k = 7, 8 groups);
``--paper``: the paper config (ResNet-50, 256 x 704, 256-wide depth net, 80 context channels).
"""
from __future__ import annotations

import argparse
import dataclasses
import functools

import torch
from bench_splat import interleaved_ms, nuscenes_rig  # (benchmarks/, the script's folder)
from common import add_out, emit

from pipelines.core.config import ModelConfig
from pipelines.core.geometry import make_transform
from pipelines.core.transforms import curr2prev_transforms
from pipelines.model.depthnet import DepthEncoder
from pipelines.model.stereo import PrevFrame

# ResNet-18 at torchvision width (so its checkpoints load); every width after the backbone halved
SMALL = ModelConfig(backbone_depth=18, neck_level_channels=64, depth_channels=128,
                    context_channels=40, stereo_channels=32, stereo_cost_widths=(16, 8))
MEAN_MOTION = make_transform([3.19, -0.05, 0.0], [1.0, 0.0, 0.0, 0.0])  # ego at t relative to t - 0.5 s


def variants(base: ModelConfig) -> dict[str, ModelConfig]:
    """mono, stereo with k Gaussian-spaced hypotheses, stereo over every bin."""
    return {
        "mono": dataclasses.replace(base, stereo=False),
        f"stereo_k{base.stereo_k}": base,
        "stereo_all_bins": dataclasses.replace(base, stereo_k=base.depth_bins, stereo_uniform=True),
    }


def make_inputs(cfg: ModelConfig, image_size: tuple[int, int], device: str) -> dict:
    """Current images + rig, and the previous keyframe (mean nuScenes ego motion) as a :class:`PrevFrame`."""
    g = torch.Generator().manual_seed(0)
    k, s2e, aug = nuscenes_rig(image_size, device=device)
    images = torch.randn(1, 6, 3, *image_size, generator=g).to(device)
    e2g_curr = torch.tensor(MEAN_MOTION, dtype=torch.float32, device=device).expand(1, 6, 4, 4)
    e2g_prev = torch.eye(4, device=device).expand(1, 6, 4, 4)
    with torch.no_grad():
        enc = DepthEncoder(cfg).to(device).eval()
        match = enc.matching_features(torch.randn(1, 6, 3, *image_size, generator=g).to(device))
    prev = PrevFrame(match, k, aug, curr2prev_transforms(e2g_curr, s2e, e2g_prev, s2e))
    return dict(images=images, intrinsics=k, sensor2ego=s2e, img_aug=aug, prev=prev)


def build(configs: dict[str, ModelConfig], device: str) -> dict[str, DepthEncoder]:
    """One encoder per variant, all sharing the mono variant's weights."""
    torch.manual_seed(0)
    models = {name: DepthEncoder(cfg).to(device) for name, cfg in configs.items()}
    shared = next(iter(models.values())).state_dict()
    for m in models.values():
        m.load_state_dict(shared, strict=False)
    return models


def run(model: DepthEncoder, x: dict, train: bool) -> None:
    """One inference forward, or one training forward + backward."""
    model.train(train)
    with torch.set_grad_enabled(train):
        out = model(x["images"], x["intrinsics"], x["sensor2ego"], x["img_aug"], x["prev"])
        if train:
            (out.depth_logits.float().mean() + out.context.float().mean()).backward()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--paper", action="store_true", help="paper config instead of the small CPU one")
    ap.add_argument("--no-train", action="store_true", help="skip the forward + backward timing")
    ap.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    args = add_out(ap).parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    base, image_size = (ModelConfig(), (256, 704)) if args.paper else (SMALL, (128, 352))
    configs = variants(base)
    models = build(configs, args.device)
    x = make_inputs(base, image_size, args.device)
    names = list(configs)
    report: dict = {"device": torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu",
                    "threads": torch.get_num_threads(), "image": list(image_size), "cameras": 6,
                    "config": {k: v for k, v in dataclasses.asdict(base).items() if k != "backbone_weights"}}
    for mode in ("infer",) + (() if args.no_train else ("train",)):
        steps = {name: functools.partial(run, m, x, mode == "train") for name, m in models.items()}
        times = interleaved_ms(steps, args.repeats, args.device)
        report[mode] = times
        for clock, ms in list(times.items()):
            report[mode][f"{clock}_ratio_k_over_mono"] = round(ms[names[1]] / ms[names[0]], 2)
            report[mode][f"{clock}_ratio_all_over_k"] = round(ms[names[2]] / ms[names[1]], 2)
    emit(report, args.out, precision="float32")


if __name__ == "__main__":
    main()
