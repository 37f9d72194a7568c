"""The shells stay readable: no function in a process package is longer than 80 lines unless a
comment inside it says why (a line starting ``# long:``)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHELLS = (
    "agents",
    "protocol",
    "sim",
    "mocap_gateway",
    "robot_driver",
    "human_console",
    "viewer",
    "launcher",
    "report",
    "runlog",
    "stlfleet",
    "scenarios",
)
LIMIT = 80


def long_functions() -> list[str]:
    found = []
    for pkg in SHELLS:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            lines = path.read_text(encoding="utf-8").splitlines()
            for node in ast.walk(ast.parse("\n".join(lines), filename=str(path))):
                if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    continue
                body = lines[node.lineno - 1 : node.end_lineno]
                if len(body) > LIMIT and not any(s.strip().startswith("# long:") for s in body):
                    rel = path.relative_to(ROOT)
                    found.append(f"{rel}:{node.lineno} {node.name} ({len(body)} lines)")
    return found


def test_no_shell_function_is_longer_than_80_lines_without_a_reason() -> None:
    assert long_functions() == []
