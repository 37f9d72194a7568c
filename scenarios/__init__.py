"""The example scenarios that ship with stlfleet, as package data.

``stlfleet run vineyard`` names a bundled scenario; any other argument is a path to a TOML file.
``stlfleet scenarios`` lists them and copies one out for editing.
"""

from __future__ import annotations

from importlib.resources import as_file, files
from pathlib import Path

SUFFIX = ".toml"


def bundled() -> dict[str, str]:
    """Bundled scenario names (file stem) → their TOML text."""
    root = files(__name__)
    return {
        entry.name.removesuffix(SUFFIX): entry.read_text(encoding="utf-8")
        for entry in sorted(root.iterdir(), key=lambda e: e.name)
        if entry.name.endswith(SUFFIX)
    }


def description(text: str) -> str:
    """The opening comment of a scenario file, as one line (what the scenario is about)."""
    lines = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("# ").strip())
    first = " ".join(lines)
    return first.split(". ")[0].rstrip(".") if first else ""


def resolve(name_or_path: str | Path) -> Path:
    """A scenario path: an existing file as given, else the bundled scenario of that name.

    Raises ``FileNotFoundError`` naming the bundled scenarios when neither exists.
    """
    path = Path(name_or_path)
    if path.exists():
        return path
    stem = path.name.removesuffix(SUFFIX)
    entry = files(__name__) / f"{stem}{SUFFIX}"
    if str(name_or_path) == stem and entry.is_file():
        with as_file(entry) as real:
            return Path(real)
    names = ", ".join(bundled()) or "none"
    raise FileNotFoundError(
        f"cannot read scenario {str(name_or_path)!r}: no such file, and no bundled scenario of "
        f"that name (bundled: {names})"
    )
