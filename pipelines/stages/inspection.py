"""``sfcli inspect``: describe a store, a checkpoint or a nuScenes-format dataset root."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr
from rich.console import Console
from rich.table import Table

from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.contract import StageError, human_bytes, is_url
from pipelines.data.history_store import layout_of

_out = Console()


def describe(path: str) -> dict:
    """What is at ``path``: kind, stage, config, upstream fingerprints, arrays, completion, split counts."""
    if stores.exists(path):
        return describe_store(stores.open_store(path), path)
    p = Path(path)
    if not is_url(path) and p.is_file() and p.suffix in (".pt", ".pth"):
        return describe_checkpoint(p)
    if not is_url(path) and p.is_dir():
        return describe_dataset(p)
    raise StageError(f"{path}: nothing sfcli can describe here (not a zarr store, .pt checkpoint or dataset root)")


def _arrays(group: zarr.Group, prefix: str = "") -> list[dict]:
    rows = []
    for name, arr in sorted(group.arrays(), key=lambda kv: kv[0]):
        rows.append({"name": prefix + name, "shape": list(arr.shape), "dtype": str(arr.dtype),
                     "chunks": list(arr.chunks), "compressors": [type(c).__name__ for c in arr.compressors],
                     "stored_bytes": int(arr.nbytes_stored())})
    for name, sub in sorted(group.groups(), key=lambda kv: kv[0]):
        rows += _arrays(sub, f"{prefix}{name}/")
    return rows


def _split_counts(group: zarr.Group) -> dict[str, int]:
    names = group.attrs.get("splits")
    if not names or "samples/split" not in group:
        return {}
    split = np.asarray(group["samples/split"][:])
    counts = {n: int((split == i).sum()) for i, n in enumerate(names)}
    if (split < 0).any():
        counts["(none)"] = int((split < 0).sum())
    return counts


def describe_store(group: zarr.Group, path: str) -> dict:
    """Attributes, arrays and completion of a zarr store."""
    attrs = dict(group.attrs)
    done = stores.rows_done(group)
    return {
        "kind": "store", "path": str(path), "stage": attrs.get("stage"),
        "package_version": attrs.get("package_version"), "complete": bool(attrs.get("complete", False)),
        "fingerprint": attrs.get("fingerprint"), "upstream": attrs.get("upstream", {}),
        "rows_done": [int(done.sum()), int(len(done))] if len(done) else None,
        "split_counts": _split_counts(group), "config": attrs.get("config"),
        "attributes": {k: v for k, v in attrs.items()
                       if k not in ("config", "upstream", "stage", "package_version", "complete", "fingerprint")},
        "arrays": _arrays(group), "stored_bytes": stores.stored_bytes(group), "history": _history(attrs),
    }


def _history(attrs: dict) -> str | None:
    """A history store's T and layout (``T = 16, shared layout``); None for other stores."""
    if attrs.get("stage") != "costvolume":
        return None
    return f"T = {attrs.get('frames')}, {layout_of(attrs)} layout"


def describe_checkpoint(path: Path) -> dict:
    """Metadata of a checkpoint saved by this project (loaded with ``weights_only=True``)."""

    ckpt = load_checkpoint(path)
    state = ckpt.get("model", ckpt.get("state_dict", {}))
    params = sum(int(v.numel()) for v in state.values() if hasattr(v, "numel")) if isinstance(state, dict) else 0
    meta = {k: v for k, v in ckpt.items()
            if k not in ("model", "state_dict", "optimizer", "ema", "torch_rng", "config", "upstream", "stage",
                         "complete", "fingerprint")}
    return {"kind": "checkpoint", "path": str(path), "stage": ckpt.get("stage"), "parameters": params,
            "tensors": len(state) if isinstance(state, dict) else 0, "complete": ckpt.get("complete"),
            "fingerprint": ckpt.get("fingerprint"), "upstream": ckpt.get("upstream", {}),
            "config": ckpt.get("config"), "has_ema": bool(ckpt.get("ema")), "meta": meta,
            "stored_bytes": path.stat().st_size}


def describe_dataset(root: Path) -> dict:
    """Table row counts of each nuScenes-format version folder under ``root``, and its splits."""
    versions = {}
    for vdir in sorted(p for p in root.iterdir() if (p / "scene.json").is_file()):
        counts = {f.stem: len(json.loads(f.read_text())) for f in sorted(vdir.glob("*.json"))
                  if f.name != "splits.json"}
        splits = json.loads((vdir / "splits.json").read_text()) if (vdir / "splits.json").is_file() else {}
        versions[vdir.name] = {"tables": counts, "split_scenes": {k: len(v) for k, v in splits.items()}}
    if not versions:
        raise StageError(f"{root}: no <version>/scene.json below this folder; not a nuScenes-format dataset")
    record = root / "sfcli-synth.json"
    synth = json.loads(record.read_text()) if record.is_file() else None
    return {"kind": "dataset", "path": str(root), "stage": "synth" if synth else None, "versions": versions,
            "synth_stats": synth["stats"] if synth else None,
            "preview": str(root / "preview.png") if (root / "preview.png").is_file() else None}


def print_description(info: dict) -> None:
    """Render :func:`describe`'s dict as rich tables."""
    head = Table(show_header=False, box=None, title=f"{info['kind']}: {info['path']}")
    for key in ("stage", "history", "package_version", "complete", "fingerprint", "rows_done", "parameters", "tensors",
                "has_ema", "preview"):
        if info.get(key) is not None:
            head.add_row(key, str(info[key]))
    if "stored_bytes" in info:
        head.add_row("size", human_bytes(info["stored_bytes"]))
    for name, up in (info.get("upstream") or {}).items():
        head.add_row(f"upstream {name}", json.dumps(up, default=str)[:120])
    for name, n in (info.get("split_counts") or {}).items():
        head.add_row(f"split {name}", str(n))
    for name, v in (info.get("meta") or {}).items():
        head.add_row(name, str(v)[:120])
    _out.print(head)
    if info.get("arrays"):
        t = Table("array", "shape", "dtype", "chunks", "stored")
        t.columns[0].no_wrap = True
        for a in info["arrays"]:
            t.add_row(a["name"], str(tuple(a["shape"])), a["dtype"], str(tuple(a["chunks"])),
                      human_bytes(a["stored_bytes"]))
        _out.print(t)
    for version, v in (info.get("versions") or {}).items():
        t = Table("table", "rows", title=f"{version} (splits: {v['split_scenes']})")
        for name, n in v["tables"].items():
            t.add_row(name, str(n))
        _out.print(t)
