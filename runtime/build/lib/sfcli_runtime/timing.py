"""``timing.json``: per-frame wall milliseconds per phase -> median / p90 / mean per phase and in total, FPS."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

WARMUP_FRAMES = 1  # the first frame builds the splat plan and allocates: left out of the latency statistics


def stats(values: Sequence[float]) -> dict[str, float]:
    """Median, p90 and mean of ``values`` (ms), rounded to µs."""
    v = np.asarray(values, np.float64)
    return {"median": round(float(np.median(v)), 3), "p90": round(float(np.percentile(v, 90)), 3),
            "mean": round(float(v.mean()), 3)}


def timing_report(per_frame: Sequence[dict[str, float]], *, phases: Sequence[str], frames: int, device: str,
                  runtime: str, notes: dict[str, str] | None = None, warmup: int = WARMUP_FRAMES) -> dict:
    """Per phase and total median / p90 / mean ms over the frames after the first ``warmup``, FPS (1000 / median
    total); ``phase_notes`` says what a phase covers where a runtime draws it otherwise."""
    timed = list(per_frame[warmup:]) or list(per_frame)
    total = [sum(f[p] for p in phases) for f in timed]
    return {"history_frames": frames, "device": device, "runtime": runtime, "phase_notes": dict(notes or {}),
            "frames": len(per_frame), "timed_frames": len(timed), "warmup_frames": len(per_frame) - len(timed),
            "phases_ms": {p: stats([f[p] for f in timed]) for p in phases}, "total_ms": stats(total),
            "fps": round(1e3 / float(np.median(total)), 3), "fps_mean": round(1e3 / float(np.mean(total)), 3),
            "per_frame_ms": [{p: round(f[p], 3) for p in phases} for f in per_frame]}
