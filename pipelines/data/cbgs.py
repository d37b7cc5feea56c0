"""Class-balanced grouping and sampling (CBGS, Zhu et al. 2019) of a training split, as mmdetection3d does it.

The reference (``mmdet3d/datasets/dataset_wrappers.py``, ``CBGSDataset._get_sample_indices``, in Divadi/SOLOFusion):

- a sample's classes are the unique names of its GT boxes that are detection classes (``NuScenesDataset.get_cat_ids``,
  ``mmdet3d/datasets/nuscenes_dataset.py``); the training set has ``use_valid_flag=True``, so only boxes whose
  ``valid_flag`` is set (LiDAR + radar points > 0) count. Here: the boxes the training GT keeps, i.e. with
  ``[data] seen_boxes_only`` those with ``num_pts > 0`` (the same rule), else all boxes;
- ``n_c`` = the samples holding class ``c``, ``D = sum_c n_c`` (a sample counts once per class it holds); class
  ``c``'s fraction is ``n_c / D`` and its ratio ``(1 / K) / (n_c / D)``;
- ``int(n_c * ratio_c)`` (about ``D / K``) samples are drawn with replacement from the samples holding ``c``, the
  classes one after the other; the list (about ``D`` long: the mean number of classes per sample times the split)
  is what the sampler then shuffles. Samples without any counted box are never drawn.

Where this differs: ``K`` is the number of classes present in the split (the reference takes every class and
divides by zero when one is absent; with all present the two agree, float for float); the reference draws its
list once per run from the global numpy RNG, here each epoch draws its own from ``(seed, epoch)``, so a resumed
run replays it exactly. Like the reference, every copy of a repeated sample is augmented afresh (the trainer keys
repeats with their copy number, :func:`pipelines.core.trainer.copy_numbers`).
"""
from __future__ import annotations

import numpy as np

from pipelines.core.contract import StageError
from pipelines.core.vocabulary import DETECTION_CLASSES
from pipelines.data.reader import IngestReader


def class_sets(labels: np.ndarray, offsets: np.ndarray, keep: np.ndarray, *, num_classes: int) -> np.ndarray:
    """``[N, K]`` bool: sample ``n`` holds a kept box of class ``k``. ``labels`` ``[M]`` class indices of the boxes,
    ragged by sample with ``offsets`` ``[N + 1]``; ``keep`` ``[M]`` bool: the boxes that count."""
    sample = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))   # [M] each box's sample
    has = np.zeros((len(offsets) - 1, num_classes), dtype=bool)
    has[sample[keep], np.asarray(labels, np.int64)[keep]] = True
    return has


def store_class_sets(reader: IngestReader, rows: np.ndarray, *, seen_only: bool) -> np.ndarray:
    """``[len(rows), K]`` bool: the detection classes of each row's training GT (``seen_only``: boxes with points)."""
    labels, offsets, keep = reader.box_labels(seen_only=seen_only)      # [M], [N + 1], [M]
    return class_sets(labels, offsets, keep, num_classes=len(DETECTION_CLASSES))[rows]


def require_boxes(has: np.ndarray, split: str, *, seen_only: bool) -> np.ndarray:
    """``has`` ``[S, K]``, refused in one line when no sample of the training split holds a box to balance on."""
    if not has.any():
        which = "GT boxes with LiDAR or radar points" if seen_only else "GT boxes"
        raise StageError(f"[data] cbgs = true: training split '{split}' ({len(has)} samples) has no {which} to "
                         f"balance the classes of; set [data] cbgs = false or train on an annotated split")
    return has


def draw_counts(has: np.ndarray) -> np.ndarray:
    """``[K]`` int64: how many samples each class draws, ``int(n_c * ratio_c)`` (0 for absent classes)."""
    n = has.sum(0)                                                      # [K] samples holding each class
    present, counts = n > 0, np.zeros(len(n), dtype=np.int64)
    if present.any():
        ratio = (1.0 / present.sum()) / (n[present] / n.sum())          # the reference's float order
        counts[present] = (n[present] * ratio).astype(np.int64)         # int(): truncation, as the reference
    return counts


def balanced_length(has: np.ndarray) -> int:
    """The length of every epoch's class-balanced list (it depends on the counts only, not on the draw)."""
    return int(draw_counts(has).sum())


def balanced_items(has: np.ndarray, seed: int, epoch: int) -> np.ndarray:
    """``[L]`` int64 sample indices of epoch ``epoch``'s class-balanced list, class by class (the trainer permutes it).

    Drawn from a child of the ``(seed, epoch)`` seed sequence: independent of the batch permutation, which the
    ``(seed, epoch)`` generator itself draws, and of the augmentations (``(seed, epoch, row)``)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, epoch]).spawn(1)[0])
    draws = [rng.choice(np.flatnonzero(has[:, c]), k) for c, k in enumerate(draw_counts(has)) if k > 0]
    return np.concatenate(draws).astype(np.int64) if draws else np.zeros(0, np.int64)
