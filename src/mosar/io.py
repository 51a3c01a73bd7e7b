"""Atomic writes of results (a leaf module: anything may import it)."""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path


def strict_json(data):
    """``data`` with every non-finite float (NaN, +-inf) replaced by ``None``: strict JSON parsers reject
    the bare ``NaN`` that Python's json module writes."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {k: strict_json(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [strict_json(v) for v in data]
    return data


def write_json_atomic(path: str | Path, data) -> None:
    """Write strict JSON (non-finite numbers as null) via a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(strict_json(data), indent=2, allow_nan=False))
    os.replace(tmp, path)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write text via a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def metrics_line(metrics: dict) -> str:
    """One line of a JSON-lines log in strict JSON: a non-finite number (a rate with no episodes) is null,
    so jq, pandas and every strict parser read the log; :func:`read_metrics` turns null back into NaN."""
    return json.dumps(strict_json(metrics), allow_nan=False)


def read_metrics(path: str | Path) -> list[dict]:
    """The records of a JSON-lines log, each top-level null read as NaN (written by :func:`metrics_line`)."""
    records, _ = read_metrics_lines(path)
    return [{k: float("nan") if v is None else v for k, v in record.items()} for _, record in records]


def read_metrics_lines(path: str | Path) -> tuple[list[tuple[str, dict]], str]:
    """The (line, record) pairs of a JSON-lines log, each line parsed once, and its torn last line (``""``
    if none): a line that does not parse and ends the file is what a kill during its write leaves; one that
    does not parse elsewhere is an error naming its line number."""
    lines = [line for line in Path(path).read_text(errors="replace").splitlines() if line.strip()]
    records = []
    for i, line in enumerate(lines):
        try:
            records.append((line, json.loads(line)))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                return records, line
            raise ValueError(f"{str(path)!r} line {i + 1} is not JSON: {line[:60]!r}") from None
    return records, ""


def check_writable_dir(path: str | Path, what: str = "--out") -> Path:
    """Create ``path`` if needed and check a file can be written there: a clear error before any long
    start-up, not a PermissionError or NotADirectoryError minutes later."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".write_check_{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(
            f"{what} {str(p)!r} is not a writable directory ({type(e).__name__}: {e.strerror or e})"
        ) from None
    return p


@contextlib.contextmanager
def exclusive_dir(path: str | Path, what: str = "run") -> Iterator[None]:
    """Hold an exclusive lock on directory ``path`` (``path/.lock``, flock) while the body writes there: a
    second process that resumes the same run while the first still writes fails at once, naming the
    holder's pid, instead of both appending to one log. The kernel drops the lock when its holder exits,
    killed or not, so a stale lock file never blocks a resume."""
    lock = Path(path) / ".lock"
    f = open(lock, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "unknown"
        f.close()
        raise ValueError(
            f"{str(path)!r} is in use by another {what} (pid {holder}): wait for it to end, or stop it "
            f"(kill {holder}) and resume"
        ) from None
    try:
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        yield
    finally:
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
