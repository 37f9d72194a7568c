"""Helpers shared by the tests that start real stlfleet processes."""

from __future__ import annotations

import os
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PythonChild:
    """A ``python -c CODE ARGS…`` child process whose merged stdout/stderr lines are read on a
    thread, so a test can wait for a line without blocking on the pipe."""

    def __init__(self, code: str, *args: str, name: str = "child") -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        self.name = name
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, *args],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def _take(self) -> None:
        while True:
            try:
                line = self._queue.get_nowait()
            except queue.Empty:
                return
            if line is not None:
                self.lines.append(line)

    def expect(self, text: str, timeout: float) -> str:
        """The first output line (read so far or within ``timeout`` s) containing ``text``."""
        self._take()
        for line in self.lines:
            if text in line:
                return line
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._queue.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                pytest.fail(f"{self.name} timed out before {text!r}; output: {self.lines}")
            if line is None:
                pytest.fail(f"{self.name} exited before {text!r}; output: {self.lines}")
            self.lines.append(line)
            if text in line:
                return line

    def output(self) -> str:
        self._take()
        return "\n".join(self.lines)

    def finish(self, timeout: float = 5.0) -> int:
        """Wait for the process to end; its return code."""
        rc = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=5.0)
        self._take()
        return rc

    def close(self) -> None:
        """Kill the process if it still runs and release its pipe."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        self._reader.join(timeout=5)
        self._take()
        assert self.proc.stdout is not None
        self.proc.stdout.close()
