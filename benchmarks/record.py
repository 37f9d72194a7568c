"""What every benchmark writes next to the figures it prints: one JSON document with the
machine it ran on."""

from __future__ import annotations

import json
import platform
from pathlib import Path
from typing import Any


def write_json(path: Path, doc: dict[str, Any]) -> None:
    """Write ``doc`` to ``path`` as indented JSON, after the machine and processor it was
    measured on, and say so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    machine = {"machine": platform.platform(), "processor": platform.processor()}
    path.write_text(json.dumps({**machine, **doc}, indent=1))
    print(f"wrote {path}")
