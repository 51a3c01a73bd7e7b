"""Env workers in another Python interpreter: a suite whose simulator needs its own venv (LIBERO: robosuite 1.4 and
mujoco < 4) names it (``suite.python``) and ``SubprocEnvs`` starts its workers there.

The worker is ``python -m mosar.envs.foreign FD``: the same env-worker loop (``mosar.envs.vector._worker``) over a
``multiprocessing`` connection whose socket it inherits, so the protocol, the timeouts, restarts and replays are
those of every other worker. Only the ``mosar`` package travels to that interpreter (a directory holding a link to
it is its ``PYTHONPATH``): the simulator's own numpy and mujoco load there, never this venv's. Its output goes to a
log file named in the error when it dies.
"""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from functools import lru_cache
from pathlib import Path

import mosar


@lru_cache(maxsize=1)
def package_path() -> str:
    """A directory holding only a link to this ``mosar`` package (the foreign interpreter's PYTHONPATH)."""
    d = tempfile.mkdtemp(prefix="mosar-path-")
    os.symlink(Path(mosar.__file__).resolve().parent, Path(d) / "mosar")
    atexit.register(shutil.rmtree, d, True)
    return d


def foreign_env() -> dict[str, str]:
    """The environment of a process in another interpreter: this one's, less its Python paths and venv, with only
    the ``mosar`` package on ``PYTHONPATH``."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    return env | {"PYTHONPATH": package_path()}


class ForeignWorker:
    """A worker process in interpreter ``python`` behind the members ``SubprocEnvs`` uses of a
    ``multiprocessing.Process`` (pid, is_alive, join, kill, terminate)."""

    def __init__(self, python: str, child_conn, args: tuple) -> None:
        if not Path(python).exists():
            raise FileNotFoundError(f"env worker interpreter {python!r} does not exist")
        env = foreign_env() | {"OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        fd = child_conn.fileno()
        self.log = Path(package_path()) / f"worker-{os.getpid()}-{id(self)}.log"
        with open(self.log, "wb") as log:
            self._popen = subprocess.Popen(
                [python, "-m", "mosar.envs.foreign", str(fd)],
                pass_fds=[fd],
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        self.pid = self._popen.pid
        self._args = args

    def start_with(self, parent_conn) -> None:
        """Send the worker its envs (specs, suite, seed, render); it replies once they are built."""
        parent_conn.send(self._args)

    def is_alive(self) -> bool:
        return self._popen.poll() is None

    def join(self, timeout: float | None = None) -> None:
        try:
            self._popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pass

    def kill(self) -> None:
        self._popen.kill()

    def terminate(self) -> None:
        self._popen.terminate()

    def last_output(self, lines: int = 3) -> str:
        try:
            text = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])[:500]


def main() -> None:  # pragma: no cover - runs in the foreign interpreter
    from multiprocessing.connection import Connection

    from mosar.envs.vector import _worker  # cycle: vector starts these workers

    conn = Connection(int(sys.argv[1]))
    specs, suite, seed, render = conn.recv()
    _worker(conn, specs, suite, seed, render)


if __name__ == "__main__":  # pragma: no cover
    main()
