"""Files that survive crashes and concurrent writers: locks, atomic writes, tolerant JSON lines.

Every file another process or a later run reads back goes through here:

- `lock(path)` is an advisory `flock` on `path`. It is released when the holder exits, however it
  exits, so a killed process never leaves a stale lock behind. The holder's pid is written into
  the lock file only to name it in the refusal message.
- `open_atomic(path)` / `save_json(path, obj)` write a temporary sibling and rename it over `path`
  once complete, so a reader sees the old file or the new one, never half of one.
- `atomic_directory(path)` builds a directory in a temporary sibling and swaps it in whole, under
  a writer lock, so a reader sees the old directory or the new one and a killed writer leaves
  only a leftover that the next writer removes.
- `array_digest(array)` is the sha256 that the checkpoints and flat datasets record per array, so
  a file damaged after it was written is an error when read, not silently different numbers.
- `load_jsonl(path)` reads a JSON-lines file, skipping lines that do not parse, and cuts a torn
  last line (a run killed mid-append) so that the next append starts a line of its own.

POSIX only (fcntl), like the rest of the project's tooling.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator

import numpy as np


class LockedError(RuntimeError):
    """Another process holds a lock that this one needs exclusively."""


@contextlib.contextmanager
def lock(path: str | os.PathLike, *, what: str, wait: bool = False) -> Iterator[None]:
    """Holds an exclusive lock on `path` (created, with its folder) for the `with` block.

    With `wait=False` a lock held by another process raises `LockedError` naming `what` and the
    holder's pid; with `wait=True` it blocks until the holder lets go. Locks are per open file,
    so one process taking the same lock twice also gets `LockedError` (or waits forever).
    """
    path = os.path.abspath(os.fspath(path))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise LockedError(
                f"{what} is in use by another process (pid {holder}; lock file {path})"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


@contextlib.contextmanager
def open_atomic(path: str | os.PathLike, mode: str = "w") -> Iterator:
    """A file object (`mode` "w" or "wb") whose contents replace `path` when the block ends.

    The data goes to a temporary file beside `path` (its folder is created), is flushed to disk,
    and is renamed over `path` only if the block finishes without an exception; otherwise the
    temporary file is removed and `path` is untouched. The file gets the mode a plain `open`
    would give it (0666 less the umask), not mkstemp's 0600.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = os.path.abspath(os.fspath(path))
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


@contextlib.contextmanager
def atomic_directory(
    path: str | os.PathLike,
    *,
    what: str,
    check: Callable[[str], None] = lambda path: None,
    wait: bool = False,
) -> Iterator[tuple[str, str]]:
    """Yields (absolute path, temporary sibling directory); when the block ends without an
    exception the sibling replaces `path` (whatever was there is removed only after the new one
    is in place), otherwise the sibling is removed and `path` is untouched.

    Holds the writer lock `.<basename>.lock` beside `path` throughout (`lock`, naming `what`:
    LockedError, or with `wait` a wait for the other writer). `check(path)` raises when `path`
    may not be replaced; it runs before the work and again before the swap. Leftovers of killed
    writers are removed; the new directory gets 0777 less the umask.
    """
    path = os.path.abspath(os.fspath(path))
    parent, base = os.path.split(path)
    os.makedirs(parent, exist_ok=True)
    with lock(os.path.join(parent, f".{base}.lock"), what=what, wait=wait):
        check(path)
        # Holding the lock, any leftover of an earlier write is a dead writer's.
        for leftover in os.listdir(parent):
            if leftover.startswith((f".{base}.incomplete-", f".{base}.old-")):
                shutil.rmtree(os.path.join(parent, leftover), ignore_errors=True)
        tmp = tempfile.mkdtemp(prefix=f".{base}.incomplete-", dir=parent)
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp's 0700 would hide it from others
        try:
            yield path, tmp
            # Again: a process that does not take the lock may have created `path` meanwhile.
            check(path)
            if os.path.exists(path):
                old = tempfile.mkdtemp(prefix=f".{base}.old-", dir=parent)
                os.rename(path, os.path.join(old, base))
                os.rename(tmp, path)
                shutil.rmtree(old)
            else:
                os.rename(tmp, path)
        finally:
            if os.path.exists(tmp):
                shutil.rmtree(tmp)


def array_digest(array) -> str:
    """sha256 hex of a numpy array's dtype, shape and bytes."""
    array = np.ascontiguousarray(array)
    h = hashlib.sha256(f"{array.dtype.name} {array.shape} ".encode())
    h.update(array.tobytes())
    return h.hexdigest()


def save_json(path: str | os.PathLike, obj, indent: int = 1, **dump_kwargs) -> None:
    """Writes `obj` as JSON to `path` atomically (see `open_atomic`), creating its folder."""
    with open_atomic(path) as f:
        json.dump(obj, f, indent=indent, **dump_kwargs)


def current_umask() -> int:
    """The process umask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def load_jsonl(path: str | os.PathLike) -> list[dict]:
    """The JSON objects of a JSON-lines file, in order ([] when it does not exist).

    Lines that do not parse as a JSON object are skipped, with one line on stderr saying how
    many. A last line without its newline (a writer killed mid-append) is cut from the file
    when it does not parse, or completed with the newline when it does, so the file again ends
    at a line boundary and the next append is a line of its own.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        return []
    with open(path, "rb") as f:
        data = f.read()
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    records, skipped = [], 0
    for line in lines:
        if line.strip():
            record = _parse(line)
            if record is None:
                skipped += 1
            else:
                records.append(record)
    if tail.strip():
        record = _parse(tail)
        with open(path, "r+b") as f:
            if record is None:
                skipped += 1
                f.truncate(len(data) - len(tail))
            else:
                records.append(record)
                f.seek(0, os.SEEK_END)
                f.write(b"\n")
    if skipped:
        print(f"{path}: skipped {skipped} unreadable line(s) (a torn write?)", file=sys.stderr)
    return records


def _parse(line: bytes) -> dict | None:
    try:
        record = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) else None
