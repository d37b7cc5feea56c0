"""Write the embedded official nuScenes scene lists (``nuscenes_splits.json``) from the nuscenes-devkit.

``python tools/make_splits.py [OUT]`` (a maintainer's script, not part of the package) writes
``{split name: [scene names]}`` for the splits named in
:data:`pipelines.data.splits.VERSION_SPLITS` (train, val, test, mini_train, mini_val), keys sorted, one list
per line, to ``OUT`` (default: the package's own ``pipelines/data/nuscenes_splits.json``).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pipelines.data
from pipelines.data.splits import SPLITS_FILE, VERSION_SPLITS

SPLIT_NAMES: tuple[str, ...] = tuple(sorted(name for names in VERSION_SPLITS.values() for name in names))
DEFAULT_OUT = Path(pipelines.data.__file__).with_name(SPLITS_FILE)


def pick(scenes: dict[str, list[str]]) -> dict[str, list[str]]:
    """The :data:`SPLIT_NAMES` entries of the devkit's ``{split: [scene names]}``, in sorted key order."""
    return {name: list(scenes[name]) for name in SPLIT_NAMES}


def render(splits: dict[str, list[str]]) -> str:
    """``splits`` as a JSON object text: sorted keys, each split's list compact on one line."""
    lines = [f"  {json.dumps(name)}: {json.dumps(scenes)}" for name, scenes in sorted(splits.items())]
    return "{\n" + ",\n".join(lines) + "\n}\n"


def main(argv: list[str] | None = None) -> int:
    """Write the file to ``argv[0]`` (or :data:`DEFAULT_OUT`); returns the exit code."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1:
        print("usage: python tools/make_splits.py [OUT]", file=sys.stderr)
        return 2
    # The devkit is a dev/test-time dependency only (it pins numpy<2); never import it at module level.
    from nuscenes.utils.splits import create_splits_scenes

    out = Path(args[0]) if args else DEFAULT_OUT
    out.write_text(render(pick(create_splits_scenes())))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
