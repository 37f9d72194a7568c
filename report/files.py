"""Writing the report directory atomically: every file is rendered into a temporary sibling
directory first and moved into place only when all of them are complete, so a failed report
leaves the previous one as it was."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path

from stlfleet.report.run import ReportError

__all__ = ["write_all"]


def write_all(out: Path, writers: Mapping[str, Callable[[Path], None]]) -> dict[str, Path]:
    """Render every file (name → writer of that path) into a temporary sibling directory, then
    move them into ``out``; :class:`ReportError` naming ``out`` when that cannot be done."""
    if out.exists() and not out.is_dir():
        raise ReportError(out, "exists and is not a directory")
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        for name, write in writers.items():
            write(tmp / name)
        out.mkdir(parents=True, exist_ok=True)
        for name in writers:
            os.replace(tmp / name, out / name)
    except OSError as exc:
        raise ReportError(out, f"cannot write the report: {exc.strerror or exc}") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {name: out / name for name in writers}
