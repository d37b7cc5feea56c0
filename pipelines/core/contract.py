"""The stage contract (docs/DESIGN.md section 8), built once and used by every stage.

- :class:`StageError`: bad input; the CLI prints its one line and exits with code 2.
- :func:`claim_output`: refuses to replace an output without ``--overwrite``, or to continue one
  without ``--resume``.
- :func:`atomic_dir` / :func:`atomic_file`: write under a temporary name, move into place at the end.
- :class:`StageRun`: rich progress, phase timers, bytes written, peak memory and the closing summary.
"""
from __future__ import annotations

import contextlib
import os
import resource
import shutil
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

T = TypeVar("T")
console = Console(stderr=True)


class StageError(Exception):
    """Bad input or a refused action: one line naming the file, record and field, and what to do."""


# ----------------------------------------------------------------------------- outputs
def is_url(path: str | os.PathLike) -> bool:
    """True for fsspec URLs such as ``memory://x`` or ``s3://b/k`` (but not plain paths)."""
    return "://" in str(path)


def claim_output(path: str | os.PathLike, overwrite: bool, resume: bool, complete: bool | None) -> str:
    """Decide what to do with an output location; returns ``"new"``, ``"resume"`` or ``"overwrite"``.

    ``complete`` is the existing output's state: None when nothing is there, else whether its stage finished.
    """
    if overwrite and resume:
        raise StageError("--overwrite and --resume exclude each other: pick one")
    if complete is None:
        return "new"
    if overwrite:
        return "overwrite"
    if complete:
        raise StageError(f"{path}: output already exists and is complete; pass --overwrite to replace it")
    if resume:
        return "resume"
    raise StageError(f"{path}: an interrupted run left this output incomplete; pass --resume to continue it "
                     f"or --overwrite to start again")


def remove_path(path: str | os.PathLike) -> None:
    """Delete a file or directory tree if present."""
    p = Path(path)
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


@contextlib.contextmanager
def atomic_dir(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling directory; on success it replaces ``final``, on failure it is removed."""
    final = Path(final)
    tmp = final.with_name(final.name + ".partial")
    remove_path(tmp)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        remove_path(tmp)
        raise
    remove_path(final)
    os.replace(tmp, final)


@contextlib.contextmanager
def atomic_file(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling path to write; on success it is renamed onto ``final``."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(final.name + ".partial")
    try:
        yield tmp
    except BaseException:
        remove_path(tmp)
        raise
    os.replace(tmp, final)


def dir_bytes(path: str | os.PathLike) -> int:
    """Total size of the files under ``path`` (0 for URLs)."""
    if is_url(path) or not Path(path).exists():
        return 0
    p = Path(path)
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def human_bytes(n: float) -> str:
    """1536 -> '1.5 KB' (decimal units)."""
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000.0
    return f"{n:.1f} TB"


def peak_rss_bytes() -> int:
    """Peak resident memory of this process (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


# ----------------------------------------------------------------------------- running a stage
@dataclass
class StageRun:
    """Progress bars, phase timers and the end-of-stage summary of one stage invocation."""

    stage: str
    quiet: bool = False
    phases: dict[str, float] = field(default_factory=dict)
    items: int = 0
    item_name: str = "items"
    bytes_written: int = 0
    extra: dict[str, str] = field(default_factory=dict)
    status: str = ""                                   # shown beside the progress bar (e.g. the current loss)
    hold_summary: bool = False                         # print_summary only returns it (a caller may go on)
    _t0: float = field(default_factory=time.perf_counter)

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time a named phase (accumulates if entered again)."""
        t = time.perf_counter()
        try:
            yield
        finally:
            self.phases[name] = self.phases.get(name, 0.0) + time.perf_counter() - t

    def track(self, items: Iterable[T], total: int | None, description: str) -> Iterator[T]:
        """Iterate with a rich progress bar (none when quiet); ``self.status`` is shown beside it."""
        if self.quiet:
            yield from items
            return
        columns = (TextColumn(f"[bold]{self.stage}[/] {description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                   TextColumn("{task.fields[status]}"))
        with Progress(*columns, console=console, transient=False) as bar:
            task = bar.add_task(description, total=total, rate="", status="")
            t0 = time.perf_counter()
            for n, item in enumerate(items, 1):
                yield item
                dt = time.perf_counter() - t0
                bar.update(task, advance=1, rate=f"{n / dt:.1f}/s" if dt > 0 else "", status=self.status)

    def say(self, message: str) -> None:
        """One informational line (e.g. the size about to be written)."""
        if not self.quiet:
            console.print(f"[bold]{self.stage}[/]: {escape(message)}")

    def warn(self, message: str) -> None:
        """One warning line on stderr, shown even with ``quiet`` (e.g. an image a run went on without)."""
        print(f"warning: {message}", file=sys.stderr)

    def summary(self) -> dict:
        """Items, wall time per phase, throughput, peak memory and bytes written, as a dict."""
        wall = time.perf_counter() - self._t0
        return {
            "stage": self.stage,
            "items": self.items,
            "item_name": self.item_name,
            "wall_s": round(wall, 3),
            "phases_s": {k: round(v, 3) for k, v in self.phases.items()},
            "throughput_per_s": round(self.items / wall, 3) if wall > 0 else None,
            "peak_rss_bytes": peak_rss_bytes(),
            "bytes_written": self.bytes_written,
            **self.extra,
        }

    def print_summary(self) -> dict:
        """Print the closing summary table; returns the same numbers as :meth:`summary`."""
        s = self.summary()
        if self.quiet or self.hold_summary:
            return s
        table = Table(title=f"{self.stage}: done", show_header=False, box=None)
        table.add_row(self.item_name, str(s["items"]))
        table.add_row("wall time", f"{s['wall_s']:.1f} s")
        for k, v in s["phases_s"].items():
            table.add_row(f"  {k}", f"{v:.1f} s")
        if s["throughput_per_s"] is not None:
            table.add_row("throughput", f"{s['throughput_per_s']:.2f} {self.item_name}/s")
        table.add_row("peak memory", human_bytes(s["peak_rss_bytes"]))
        table.add_row("written", human_bytes(s["bytes_written"]))
        for k, v in self.extra.items():
            table.add_row(k, str(v))
        console.print(table)
        return s


@contextlib.contextmanager
def maybe_profile(enabled: bool, trace_path: str | os.PathLike) -> Iterator[None]:
    """With ``enabled``, record a torch profiler trace (chrome JSON) to ``trace_path``."""
    if not enabled:
        yield
        return
    import torch.profiler  # here, not at the top: the CLI imports this module, and torch alone takes ~2 s to import

    with torch.profiler.profile(record_shapes=True) as prof:
        yield
    Path(trace_path).parent.mkdir(parents=True, exist_ok=True)
    prof.export_chrome_trace(str(trace_path))
    console.print(f"profile trace written to {trace_path}")


def fail(message: str) -> None:
    """Print a one-line error for a :class:`StageError` (the CLI exits 2 after it)."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    sys.stderr.flush()
