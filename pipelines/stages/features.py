"""``sfcli features``: the frozen phase-1 encoder over every keyframe, in scene order, into features.zarr.

Store layout (stage ``features``; row i = ingest row i):

| array | shape | dtype | meaning |
|---|---|---|---|
| ``frames/context`` | ``[N, 6, C, h, w]`` | float16 | context features at stride 16 |
| ``frames/depth`` | ``[N, 6, D, h, w]`` | float16 | depth probabilities (mono + stereo), softmax over D |
| ``frames/ida`` | ``[N, 6, 3, 3]`` | float32 | the test-time image transform (original pixel -> network pixel) |
| ``done`` | ``[N]`` | bool | per-row completion (resume) |

Attributes: ``image_size``, ``feature_hw``, ``depth_bins`` {min, max, step}, ``context_channels``, ``num_frames``,
``precision``, ``upstream`` {ingest, encoder}. Stereo matches each frame against the previous keyframe, whose
matching features are kept from the previous step (a scene's first frame matches against itself).

The encoder runs at its training precision as resolved on this device (:func:`encode_precision`): bfloat16
autocast where phase 1 trained under it natively, else float32. Under bfloat16 the stored values stay within
:data:`BF16_TOLERANCE` of the float32 run's (tests/model/test_phase1.py); the depth softmax is taken in
float32 either way.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
import zarr

from pipelines.core import stores
from pipelines.core.config import Config, config_to_dict, stored_config
from pipelines.core.contract import StageRun, human_bytes, is_url
from pipelines.core.distributed import shard_scenes
from pipelines.core.precision import autocast, batchnorm_in_float32, resolve_precision
from pipelines.data.pairs import PairDataset
from pipelines.data.reader import IngestReader
from pipelines.evaluation.depth import depth_report
from pipelines.model.checkpoints import encoder_model, load_encoder_checkpoint, weights_name
from pipelines.model.encoder import STRIDE, EncoderModel
from pipelines.model.stereo import PrevFrame
from pipelines.stages.common import claim_shared_output, data_shard, save_config_beside

# m: the stored values under bfloat16 against float32, the same encoder and frames: depth probabilities' largest
# absolute difference, and context's RMS difference over its RMS
BF16_TOLERANCE = {"depth_abs": 0.05, "context_rel_rms": 0.05}

CPU = torch.device("cpu")


def encode_precision(cfg: Config, device: torch.device) -> str:
    """The precision this stage encodes in: phase 1's (``[train_encoder] precision``) resolved for ``device``."""
    return resolve_precision(cfg.train_encoder.precision, device)


def precise_model(model: EncoderModel, precision: str) -> EncoderModel:
    """``model`` prepared for ``precision`` as training prepares it (batch norms fed float32 under autocast)."""
    return batchnorm_in_float32(model) if precision == "bfloat16" else model


def feature_shape(cfg: Config) -> tuple[int, int]:
    """(h, w) of the stride-16 feature maps."""
    h, w = cfg.data.image_size
    return h // STRIDE, w // STRIDE


def frame_batch(ds: PairDataset, row: int) -> dict:
    """Test-time inputs of one row as a batch of one (current images only)."""
    item = ds[(int(np.searchsorted(ds.rows, row)), 0)]
    return {k: v[None] for k, v in item.items() if torch.is_tensor(v)}


def encode_frame(model: EncoderModel, batch: dict, prev: PrevFrame | None):
    """Encoder outputs of one frame against ``prev`` (None: the frame matches against itself)."""
    images = batch["images"][:, 0]  # 1 x N x 3 x H x W
    return model.encoder(images, batch["intrinsics"], batch["sensor2ego"], batch["ida"], prev)


def scene_runs(scene: np.ndarray) -> list[np.ndarray]:
    """Rows of each scene, in order: ``[N]`` scene index -> list of row arrays."""
    starts = np.flatnonzero(np.r_[True, scene[1:] != scene[:-1]])
    return np.split(np.arange(len(scene)), starts[1:])


def create_features_store(out: str, reader: IngestReader, ckpt: dict, cfg: Config, ingest_prov: dict, *,
                          precision: str) -> zarr.Group:
    """Empty features store with provenance (``precision``: what the encoder runs in) and ``done`` flags."""
    n, (h, w), m = reader.num_samples, feature_shape(cfg), cfg.model
    g = stores.create_store(out, "features", config_to_dict(cfg),
                            {"ingest": ingest_prov, "encoder": {"stage": "encoder",
                                                                "fingerprint": ckpt["fingerprint"]}},
                            image_size=list(cfg.data.image_size), feature_hw=[h, w], num_frames=n,
                            depth_bins={"min": m.depth_min, "max": m.depth_max, "step": m.depth_step},
                            context_channels=m.context_channels, precision=precision)
    stores.empty(g, "frames/context", (n, 6, m.context_channels, h, w), np.float16)
    stores.empty(g, "frames/depth", (n, 6, m.depth_bins, h, w), np.float16)
    stores.empty(g, "frames/ida", (n, 6, 3, 3), np.float32)
    stores.empty(g, "done", (n,), bool, fill_value=False)  # one chunk per row: shards flag rows concurrently
    return g


def reopen_features_store(out: str, ckpt: dict, ingest_prov: dict, *, precision: str) -> zarr.Group:
    """The interrupted (or shared, for shards) store, refused unless started from this ingest store and encoder, in
    this ``precision`` (stores from before it was recorded ran in float32)."""
    group = stores.open_store(out, "r+")
    a = group.attrs
    same = {"stage": (a.get("stage"), "features"), "precision": (a.get("precision", "float32"), precision),
            "encoder": (stores.upstream_fingerprint(group, "encoder"), ckpt["fingerprint"]),
            "ingest": (stores.upstream_fingerprint(group, "ingest"), ingest_prov["fingerprint"])}
    stores.require_same_start(out, same, "sfcli features --overwrite")
    return group


def features_bytes(cfg: Config, n: int) -> int:
    """Uncompressed bytes of the feature arrays for ``n`` frames."""
    h, w = feature_shape(cfg)
    return n * 6 * (cfg.model.context_channels + cfg.model.depth_bins) * h * w * 2


@torch.no_grad()
def run_features(ingest: str, ckpt: dict, out: str, mode: str, run: StageRun,
                 device: torch.device = CPU, shard: tuple[int, int] = (0, 1), *,
                 dataroot: str | None = None) -> dict:
    """Encode every keyframe of ``ingest`` with the checkpoint's encoder into ``out`` (resumable).

    ``mode``: a :func:`pipelines.core.stores.open_output` mode; ``shard = (i, n)``: only scenes ``i, i + n, ...``;
    ``dataroot``: where the images are now (default: the ingest store's).
    Whichever process finds every row done after its own marks the store complete.
    """

    cfg, model = encoder_model(ckpt)
    precision = encode_precision(cfg, device)
    model = precise_model(model.to(device), precision)
    reader = IngestReader(ingest, dataroot)
    ingest_prov = stores.provenance(stores.open_store(ingest))
    n = reader.num_samples
    run.say(f"{n} frames x {features_bytes(cfg, 1) / 1e6:.1f} MB = "
            f"{human_bytes(features_bytes(cfg, n))} (float16, before compression); the encoder in {precision}")
    run.extra["precision"] = precision
    group = stores.open_output(out, mode, lambda loc: create_features_store(loc, reader, ckpt, cfg, ingest_prov,
                                                                            precision=precision),
                               lambda: reopen_features_store(out, ckpt, ingest_prov, precision=precision), shard[0])
    done = stores.rows_done(group)
    ds = PairDataset(reader, np.arange(n), cfg.data, STRIDE, train=False, pairs=False)
    todo = [rows for rows in shard_scenes(scene_runs(reader.column("scene")), shard) if not done[rows].all()]
    count = sum(int((~done[rows]).sum()) for rows in todo)
    it = run.track((r for rows in todo for r in _scene_rows(rows, done)), count, "frames")
    with run.phase("encode"), autocast(precision, device):
        _encode_rows(it, ds, model, group, device)
    run.items, run.item_name = count, "frames"
    identity = {"ingest": ingest_prov["fingerprint"], "encoder": ckpt["fingerprint"]}
    complete = stores.close_output(out, mode, lambda: stores.finalize(stores.open_store(out, "r+"), identity), shard,
                                   run.say)
    return {"complete": complete}


def _scene_rows(rows: np.ndarray, done: np.ndarray):
    """Rows of one scene still to encode, each with whether its predecessor must be re-encoded first."""
    for i, r in enumerate(rows):
        if not done[r]:
            yield int(r), (int(rows[i - 1]) if i > 0 else -1)


def _encode_rows(rows, ds: PairDataset, model: EncoderModel, group, device: torch.device) -> None:
    """Encode rows in scene order, keeping the previous frame's matching features for stereo."""
    cache: dict[int, tuple[torch.Tensor, dict]] = {}
    for row, prev_row in rows:
        batch = {k: v.to(device) for k, v in frame_batch(ds, row).items()}
        prev = None
        if model.encoder.stereo is not None and prev_row >= 0:
            if prev_row not in cache:  # resuming mid-scene: recompute the predecessor's matching features
                pb = {k: v.to(device) for k, v in frame_batch(ds, prev_row).items()}
                cache = {prev_row: (model.encoder.matching_features(pb["images"][:, 0]), pb)}
            match, pb = cache[prev_row]
            prev = PrevFrame(match, pb["intrinsics"], pb["ida"], batch["curr2prev"])
        out = encode_frame(model, batch, prev)
        cache = {row: (out.match, batch)} if out.match is not None else {}
        group["frames/context"][row] = out.context[0].half().cpu().numpy()
        group["frames/depth"][row] = out.depth_logits[0].float().softmax(1).half().cpu().numpy()
        group["frames/ida"][row] = batch["ida"][0].cpu().numpy()
        stores.mark_done(group, [row])


@torch.no_grad()
def frame_seconds(ingest: str, ckpt: dict, out: str, *, frames: int = 3,
                  device: torch.device = CPU) -> float:
    """Seconds this stage spends on one frame (encode, stereo against the previous, write), timed over the first
    scene's frames 2 .. ``frames + 1`` into a scratch store ``out``: a probe for ``sfcli demo --budget``."""
    cfg, model = encoder_model(ckpt)
    precision = encode_precision(cfg, device)
    reader = IngestReader(ingest)
    group = create_features_store(out, reader, ckpt, cfg, stores.provenance(stores.open_store(ingest)),
                                  precision=precision)
    ds = PairDataset(reader, np.arange(reader.num_samples), cfg.data, STRIDE, train=False, pairs=False)
    rows = scene_runs(reader.column("scene"))[0][:frames + 1]
    stamps: list[float] = []

    def timed():
        for i, r in enumerate(rows):
            stamps.append(time.perf_counter())
            yield int(r), (int(rows[i - 1]) if i > 0 else -1)
        stamps.append(time.perf_counter())

    with autocast(precision, device):
        _encode_rows(timed(), ds, precise_model(model.to(device), precision), group, device)
    return (stamps[-1] - stamps[1]) / max(1, len(rows) - 1)


def features(ingest_url: str, checkpoint: Path, out: str, *, report: bool, overwrite: bool, resume: bool,
             device: str, run: StageRun, shard: str | None = None, dataroot: str | None = None) -> dict:
    """``sfcli features``: per-frame context and depth of every keyframe into features.zarr (+ depth report).

    With ``report`` and a complete ``out``, only the depth report runs. ``shard`` ``"i/n"``: only scenes
    ``i, i + n, ...`` (torchrun ranks split the scenes by themselves); the process finishing last marks the store
    complete and writes the report.
    """

    ckpt = load_encoder_checkpoint(Path(checkpoint))
    run.extra["weights"] = weights_name(ckpt)
    stores.require_complete(ingest_url, "ingest", "sfcli ingest DATAROOT --out " + ingest_url)
    part, ranks, dev = data_shard(shard, device, run)
    if not (report and not overwrite and stores.state(out)):  # (under --overwrite rank 0 may be deleting out)
        mode = claim_shared_output(out, overwrite, resume, part, ranks)
        run_features(ingest_url, ckpt, out, mode, run, dev, part, dataroot=dataroot)
        if ranks.main:
            save_config_beside(out, stored_config(ckpt["config"]))
        run.bytes_written = stores.stored_bytes(stores.open_store(out))
    if report and ranks.main and stores.state(out):
        with run.phase("depth report"):
            table = depth_report(ingest_url, ckpt, dev, run, dataroot=dataroot)
        path = Path(str(out) + ".depth-report.json") if not is_url(out) else None
        if path:
            path.write_text(json.dumps(table, indent=2))
            run.extra["depth report"] = str(path)
    return run.print_summary()
