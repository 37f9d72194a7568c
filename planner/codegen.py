"""CasADi solvers' functions as generated C, compiled once per problem and cached on disk.

A solver's dependencies (cost, constraints, their derivatives) are generated as C; the library
is named by a hash of that source, the CasADi version, the compiler and its flags, so a problem of
the same shape (horizon, weights, slot counts, dynamics) finds the library of an earlier run and
only the first start pays the compile (tens of seconds at -O3). Compiling runs in a background
thread: :meth:`CodegenCache.request` returns at once, and the caller keeps using the interpreted
solver until :meth:`Pending.library` names a finished library. With no compiler, nothing is
compiled and the interpreted solver stays.

Several processes may build the same library at once (one per agent): each compiles to a file of
its own and renames it into place, so a library in the cache is always complete.

This is file IO and a child process only; no clock is read.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca

CACHE_ENV = "STLFLEET_CACHE"
DEFAULT_FLAGS = ("-O1",)  # no -march=native: a cache directory may be shared by machines


def default_cache_dir() -> Path:
    """``$STLFLEET_CACHE``, else ``$XDG_CACHE_HOME/stlfleet``, else ``~/.cache/stlfleet``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "stlfleet"


def default_compiler() -> str | None:
    """``$CC`` if set and found, else gcc, else cc; None when there is none."""
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and (path := shutil.which(name)):
            return path
    return None


_ONE_AT_A_TIME = threading.Semaphore(1)  # compiles of one process run one after another


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass
class Pending:
    """One library being compiled (or already in the cache). ``elsewhere``: another process
    holds the lock and compiles it; it is ready when the file appears."""

    path: Path
    done: threading.Event = field(default_factory=threading.Event)
    error: str = ""
    elsewhere: bool = False

    def library(self) -> Path | None:
        """The library once it is compiled, else None (still building, or it failed)."""
        if self.elsewhere and self.path.exists():
            self.done.set()
        if self.done.is_set() and not self.error and self.path.exists():
            return self.path
        return None

    @property
    def failed(self) -> bool:
        return self.done.is_set() and bool(self.error)

    def wait(self, timeout: float | None = None) -> Path | None:
        self.done.wait(timeout)
        return self.library()


@dataclass
class CodegenCache:
    """Where libraries live and how they are compiled; ``background=False`` compiles in the
    calling thread (tests, benchmarks)."""

    directory: Path = field(default_factory=default_cache_dir)
    compiler: str | None = field(default_factory=default_compiler)
    flags: tuple[str, ...] = DEFAULT_FLAGS
    background: bool = True

    def __post_init__(self) -> None:
        self.directory = Path(self.directory).expanduser()
        self._pending: dict[Path, Pending] = {}
        self._lock = threading.Lock()

    def key(self, source: str) -> str:
        h = hashlib.sha256()
        for part in (ca.__version__, self.compiler or "", " ".join(self.flags), source):
            h.update(part.encode())
            h.update(b"\0")
        return h.hexdigest()[:20]

    def request(self, solver: ca.Function, tag: str) -> Pending | None:
        """The library of ``solver``'s dependencies: already done if cached, else compiling.
        None when no compiler exists or the C cannot be generated."""
        if self.compiler is None:
            return None
        self.directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=self.directory) as tmp:
            try:
                # the oracle "nlp" (x, p) → (f, g) and the derivative functions the plugin
                # calls ("nlp_jac_g", …): nlpsol(name, plugin, "lib.so") loads them by name
                gen = ca.CodeGenerator(f"{tag}.c", {})
                gen.add(solver.oracle())
                for name in solver.get_function():
                    gen.add(solver.get_function(name))
                source = Path(gen.generate(f"{tmp}/")).read_text()
            except RuntimeError:
                return None
        lib = self.directory / f"{tag}-{self.key(source)}.so"
        with self._lock:
            if lib in self._pending:
                return self._pending[lib]
            pending = Pending(lib)
            self._pending[lib] = pending
        if lib.exists():
            pending.done.set()
            return pending
        if not self._lock_file(lib):
            pending.elsewhere = True  # another process compiles it
            return pending
        if self.background:
            threading.Thread(target=self._compile, args=(source, pending), daemon=True).start()
        else:
            self._compile(source, pending)
        return pending

    @staticmethod
    def _lock_file(lib: Path) -> bool:
        """Take ``lib``'s lock file (holding this process id); False when a live process holds
        it. A lock left by a dead process is taken over."""
        lock = lib.with_suffix(".lock")
        for _ in range(2):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(lock.read_text() or "0")
                except (OSError, ValueError):
                    pid = 0
                if pid and _alive(pid):
                    return False
                lock.unlink(missing_ok=True)
                continue
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return True
        return False

    def _compile(self, source: str, pending: Pending) -> None:
        with _ONE_AT_A_TIME:
            try:
                self._compile_now(source, pending)
            finally:
                pending.path.with_suffix(".lock").unlink(missing_ok=True)

    def _compile_now(self, source: str, pending: Pending) -> None:
        lib = pending.path
        try:
            with tempfile.TemporaryDirectory(dir=self.directory) as tmp:
                c_file = Path(tmp) / (lib.stem + ".c")
                c_file.write_text(source)
                out = Path(tmp) / lib.name
                cmd = [str(self.compiler), *self.flags, "-fPIC", "-shared", str(c_file)]
                run = subprocess.run(
                    [*cmd, "-o", str(out)], capture_output=True, text=True, check=False
                )
                if run.returncode != 0 or not out.exists():
                    pending.error = run.stderr[-2000:] or f"compiler exit {run.returncode}"
                else:
                    os.replace(out, lib)  # atomic: another process sees all of it or nothing
        except OSError as exc:
            pending.error = str(exc)
        finally:
            pending.done.set()
