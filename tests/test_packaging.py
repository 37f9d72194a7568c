"""stlfleet as a user of the released package gets it: a wheel, installed (not editable) into a
fresh virtual environment, with everything under the one ``stlfleet`` import namespace and the
example scenarios inside, so ``stlfleet check vineyard`` works right after ``pip install``.

The fresh environment takes the third-party dependencies from the test's own environment (a
``.pth`` line), so the test needs no network; stlfleet itself comes only from the wheel.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(argv: list[str], cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{argv} failed:\n{out.stdout}\n{out.stderr}"
    return out


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel built from a copy of the tracked source (the checkout stays untouched)."""
    src = tmp_path_factory.mktemp("src")
    files = _run(["git", "ls-files", "-z"], ROOT).stdout.split("\0")
    for name in filter(None, files):
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    dist = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), "."], src)
    (built,) = dist.glob("stlfleet-*.whl")
    return built


def test_the_wheel_holds_one_namespace_and_the_scenarios(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"stlfleet"}
    for pkg in ("planner", "agents", "protocol", "sim", "report", "viewer", "launcher"):
        assert f"stlfleet/{pkg}/__init__.py" in names
    assert "stlfleet/scenarios/vineyard.toml" in names
    assert not any(n.startswith("stlfleet/tests/") for n in names)


def test_installed_wheel_checks_and_lists_bundled_scenarios(wheel: Path, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path)
    py = venv / "bin" / "python"
    purelib = Path(_run([str(py), "-c", _PURELIB], tmp_path).stdout.strip())
    (purelib / "_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "-q",
            "--no-deps",
            str(wheel),
        ],
        tmp_path,
    )

    where = _run([str(py), "-c", "import stlfleet.planner as p; print(p.__file__)"], tmp_path)
    assert Path(where.stdout.strip()).is_relative_to(purelib / "stlfleet")
    assert _run([str(py), "-c", _GENERIC_NAMES], tmp_path).stdout.strip() == ""

    cli = str(venv / "bin" / "stlfleet")
    check = _run([cli, "check", "vineyard"], tmp_path)
    assert '"name": "vineyard"' in check.stdout
    listing = _run([cli, "scenarios"], tmp_path, timeout=60)
    assert "vineyard-tight" in listing.stdout and "lane-swap" in listing.stdout
    _run([cli, "scenarios", "lane-swap", "--copy", "site.toml"], tmp_path, timeout=60)
    assert '"name": "lane-swap"' in _run([cli, "check", "site.toml"], tmp_path).stdout


_PURELIB = "import sysconfig; print(sysconfig.get_paths()['purelib'])"

# the generic names stlfleet used to install at the top of site-packages
_GENERIC_NAMES = """
import importlib.util
names = ["planner", "agents", "protocol", "sim", "report", "viewer", "launcher", "stlfleet_cli"]
print(" ".join(n for n in names if importlib.util.find_spec(n) is not None))
"""
