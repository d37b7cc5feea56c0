"""nuScenes detection submissions (``results_nusc.json``) and metric files, read and written.

A submission is the devkit's format: ``{"meta": {...}, "results": {sample_token: [box, ...]}}`` with every
sample of the split present (``[]`` when it has no boxes) and each box
``{sample_token, translation [3], size [3] (w, l, h), rotation [4] (w, x, y, z), velocity [2],
detection_name, detection_score, attribute_name}`` in the global frame.

Reading validates what the devkit asserts (and a little more), raising :class:`StageError` with one line that
names the file, the sample token and the field. Rows come out in file order, which is the devkit's box order.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt

from pipelines.core.contract import StageError, atomic_file
from pipelines.core.vocabulary import ATTRIBUTE_NAMES, CLASS_INDEX, DETECTION_CLASSES
from pipelines.evaluation.metrics import ATTRIBUTE_INDEX, DetectionMetrics, EvalBoxes, MetricData, metric_details

DEFAULT_META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
# field -> width (None: scalar); all numeric.
NUMERIC_FIELDS: dict[str, int | None] = {"translation": 3, "size": 3, "rotation": 4, "velocity": 2,
                                         "detection_score": None}
REQUIRED_FIELDS = ("sample_token", "translation", "size", "rotation", "velocity", "detection_name",
                   "detection_score", "attribute_name")


# ----------------------------------------------------------------------------- reading
def _read_json(path: Path) -> dict:
    """Parse the file; one-line errors for unreadable / invalid JSON or a wrong top level."""
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        raise StageError(f"{path}: cannot read submission ({e.strerror}); check the path") from None
    except ValueError as e:
        raise StageError(f"{path}: not valid JSON ({e}); write it with `sfcli eval`") from None
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict):
        raise StageError(f"{path}: field 'results' missing or not a dict of sample_token -> list of boxes")
    if not isinstance(data.get("meta"), dict):
        raise StageError(f"{path}: field 'meta' missing or not a dict (e.g. {json.dumps(DEFAULT_META)})")
    return data


def _check_samples(path: Path, results: dict, sample_tokens: tuple[str, ...], max_boxes: int) -> None:
    """Every split sample present, none extra, each a list of at most ``max_boxes`` dicts with all fields."""
    split = set(sample_tokens)
    missing = [t for t in sample_tokens if t not in results]
    if missing:
        raise StageError(f"{path}: results: sample {missing[0]} of the split is missing ({len(missing)} missing); "
                         f"every sample must be present, with [] when it has no boxes")
    extra = [t for t in results if t not in split]
    if extra:
        raise StageError(f"{path}: results: sample {extra[0]} is not in the evaluated split ({len(extra)} extra)")
    for token, boxes in results.items():
        if not isinstance(boxes, list):
            raise StageError(f"{path}: results[{token}]: expected a list of boxes, got {type(boxes).__name__}")
        if len(boxes) > max_boxes:
            raise StageError(f"{path}: results[{token}]: {len(boxes)} boxes, at most {max_boxes} per sample allowed")
        for i, box in enumerate(boxes):
            if not isinstance(box, dict):
                raise StageError(f"{path}: results[{token}][{i}]: expected a box dict, got {type(box).__name__}")
            absent = [f for f in REQUIRED_FIELDS if f not in box]
            if absent:
                raise StageError(f"{path}: results[{token}][{i}]: missing field '{absent[0]}'")


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _bad_numeric(path: Path, boxes: list[dict], tokens: list[str], name: str, width: int | None) -> StageError:
    """Error for the first box whose ``name`` is not a number / list of ``width`` numbers (error path only)."""
    for box, token in zip(boxes, tokens):
        v = box[name]
        if width is None and not _is_number(v):
            return StageError(f"{path}: results[{token}]: box field '{name}' must be a number, got {v!r}")
        if width is not None and not (isinstance(v, list) and len(v) == width and all(map(_is_number, v))):
            return StageError(f"{path}: results[{token}]: box field '{name}' must be a list of {width} numbers, "
                              f"got {v!r}")
    return StageError(f"{path}: results: box field '{name}' could not be read as numbers")


def _numeric(path: Path, boxes: list[dict], tokens: list[str], name: str, width: int | None) -> np.ndarray:
    """Field ``name`` of all boxes -> ``[N]`` or ``[N, width]`` float64, validated."""
    shape = (len(boxes),) if width is None else (len(boxes), width)
    try:
        arr = np.array([b[name] for b in boxes]) if boxes else np.zeros(shape)
    except (TypeError, ValueError):
        raise _bad_numeric(path, boxes, tokens, name, width) from None
    if arr.shape != shape or arr.dtype.kind not in "iuf":
        raise _bad_numeric(path, boxes, tokens, name, width)
    return arr.astype(np.float64)


def _first_bad(path: Path, tokens: list[str], bad: npt.ArrayLike, name: str, what: str) -> None:
    """Raise for the first row of ``bad [N]`` (bool) if any."""
    rows = np.flatnonzero(bad)
    if len(rows):
        raise StageError(f"{path}: results[{tokens[rows[0]]}]: box field '{name}' {what} ({len(rows)} boxes)")


def _check_values(path: Path, tokens: list[str], cols: dict[str, np.ndarray]) -> None:
    """NaN / inf / sign rules: only velocity may be NaN (never inf); sizes > 0; rotations non-zero."""
    for name, arr in cols.items():
        a = arr if arr.ndim == 2 else arr[:, None]
        if name == "velocity":
            _first_bad(path, tokens, np.isinf(a).any(1), name, "is infinite (NaN is allowed for unknown)")
        else:
            _first_bad(path, tokens, ~np.isfinite(a).all(1), name, "is NaN or infinite")
    _first_bad(path, tokens, (cols["size"] <= 0).any(1), "size", "must be > 0 in w, l and h")
    _first_bad(path, tokens, ~(np.abs(cols["rotation"]).sum(1) > 0), "rotation", "is the zero quaternion")


def _names(path: Path, boxes: list[dict], tokens: list[str], name: str, index: dict[str, int],
           allow_empty: bool) -> np.ndarray:
    """String field -> ``[N]`` int64 index via ``index`` (-1 for '' when ``allow_empty``), validated."""
    values = [b[name] for b in boxes]
    idx = np.array([index.get(v, -2) if isinstance(v, str) else -2 for v in values], dtype=np.int64)
    if allow_empty:
        idx[[v == "" for v in values]] = -1
    bad = np.flatnonzero(idx == -2)
    if len(bad):
        allowed = ", ".join(index) + (", or ''" if allow_empty else "")
        raise StageError(f"{path}: results[{tokens[bad[0]]}]: box field '{name}' is {values[bad[0]]!r}; "
                         f"expected one of {allowed}")
    return idx


def load_submission(path: str | Path, sample_tokens: tuple[str, ...],
                    max_boxes_per_sample: int = 500) -> tuple[EvalBoxes, dict]:
    """Read a devkit-format submission into :class:`EvalBoxes` over ``sample_tokens``; returns (boxes, meta).

    Rows keep the file's order. An optional per-box ``num_pts`` is read as the devkit does (else -1).
    """
    path = Path(path)
    data = _read_json(path)
    results = data["results"]
    _check_samples(path, results, tuple(sample_tokens), max_boxes_per_sample)
    tokens = [t for t, boxes in results.items() for _ in boxes]
    boxes = [b for bs in results.values() for b in bs]
    wrong = [i for i, (b, t) in enumerate(zip(boxes, tokens)) if b["sample_token"] != t]
    if wrong:
        raise StageError(f"{path}: results[{tokens[wrong[0]]}]: box field 'sample_token' is "
                         f"{boxes[wrong[0]]['sample_token']!r}, not the sample it is listed under")
    cols = {name: _numeric(path, boxes, tokens, name, width) for name, width in NUMERIC_FIELDS.items()}
    _check_values(path, tokens, cols)
    label = _names(path, boxes, tokens, "detection_name", CLASS_INDEX, allow_empty=False)
    attribute = _names(path, boxes, tokens, "attribute_name", ATTRIBUTE_INDEX, allow_empty=True)
    num_pts = _numeric(path, [{"num_pts": b.get("num_pts", -1)} for b in boxes], tokens, "num_pts", None)
    position = {t: i for i, t in enumerate(sample_tokens)}
    sample = np.array([position[t] for t in tokens], dtype=np.int64)
    pred = EvalBoxes(tuple(sample_tokens), sample, cols["translation"], cols["size"], cols["rotation"], label,
                     cols["velocity"], attribute, cols["detection_score"], num_pts.astype(np.int64))
    return pred, data["meta"]


# ----------------------------------------------------------------------------- writing
def submission_dict(boxes: EvalBoxes, meta: dict | None = None) -> dict:
    """:class:`EvalBoxes` -> devkit submission dict with every sample present.

    Samples are listed in the order of their first row, then the samples without boxes in split order, so
    reading the file back gives the same row order (for rows grouped by sample).
    """
    first = np.unique(boxes.sample, return_index=True)[1]
    with_boxes = boxes.sample[np.sort(first)].tolist()
    order = with_boxes + sorted(set(range(len(boxes.sample_tokens))) - set(with_boxes))
    results: dict[str, list[dict]] = {boxes.sample_tokens[s]: [] for s in order}
    attrs = ATTRIBUTE_NAMES + ("",)
    rows = zip(boxes.sample.tolist(), boxes.translation.tolist(), boxes.size.tolist(), boxes.rotation.tolist(),
               boxes.velocity.tolist(), boxes.label.tolist(), boxes.score.tolist(), boxes.attribute.tolist())
    for s, t, sz, r, v, c, sc, a in rows:
        token = boxes.sample_tokens[s]
        results[token].append({"sample_token": token, "translation": t, "size": sz, "rotation": r, "velocity": v,
                               "detection_name": DETECTION_CLASSES[c], "detection_score": sc,
                               "attribute_name": attrs[a]})
    return {"meta": dict(DEFAULT_META if meta is None else meta), "results": results}


def write_submission(path: str | Path, boxes: EvalBoxes, meta: dict | None = None) -> None:
    """Write ``results_nusc.json`` (devkit format, every sample present), atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(submission_dict(boxes, meta)))


def write_metrics(out_dir: str | Path, metrics: DetectionMetrics, data: dict[tuple[str, float], MetricData],
                  meta: dict | None = None) -> None:
    """Write ``metrics_summary.json`` (devkit keys plus ``meta``) and ``metrics_details.json`` into ``out_dir``."""
    summary = {**metrics.serialize(), "meta": dict(DEFAULT_META if meta is None else meta)}
    with atomic_file(Path(out_dir) / "metrics_summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    with atomic_file(Path(out_dir) / "metrics_details.json") as tmp:
        tmp.write_text(json.dumps(metric_details(data), indent=2))


