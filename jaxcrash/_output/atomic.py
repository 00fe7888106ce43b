"""Writing outputs safely: atomic files, output folders and a folder lock.

- **Atomic files** (`atomic_write_text`, `atomic_write_bytes`, `atomic_write_json`,
  `atomic_write_table`, `atomic_write_csv`, `atomic_open`; figures through
  `jaxcrash._plotting.save_figure`): each writes a temporary file in the target's own folder
  (`.NAME.tmp-PID-RANDOM`, so a reader never mistakes it for an output) and renames it over
  the target with `os.replace` only once it is complete; on an error the temporary file is
  removed and the target is left as it was. A reader sees the old file or the new one, never
  half of one.
- **Output folders** (`output_folder`): creates the folder when work begins and, if the work
  fails before anything is left in a folder it created itself, removes it again.
- **The lock** (`OutputLock`): `DIR/.lock`, created with `O_CREAT | O_EXCL`, holds the
  holder's host and pid as JSON. A lock of a process on this host that is no longer running
  is stale: it is reported and taken over. Any other existing lock refuses with an
  `OutputError`.

`OutputError` (a `ValueError`: one line and exit code 2 at the CLI) says that a folder cannot
be used as asked; `IncompleteRunError` (a `RuntimeError`: exit code 1) that a run's stored
parts do not make a whole result.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import socket
import sys
import time
from pathlib import Path

LOCK_NAME = ".lock"


class OutputError(ValueError):
    """An output folder that cannot be used as asked (held by another run, locked): the message
    names the folder and what to do."""


class IncompleteRunError(RuntimeError):
    """A run's stored parts (chunks) do not make a whole result: the message says which and
    what to do."""


def _temporary(path: Path) -> Path:
    # the suffix stays last: matplotlib and pyarrow infer nothing from it, but tools might
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def is_temporary(path: Path) -> bool:
    """Whether `path` is a temporary file of these writers (left behind by a killed process)."""
    return path.name.startswith(".") and ".tmp-" in path.name


@contextlib.contextmanager
def atomic_path(path):
    """Yields a temporary path beside `path`; once the block ends without an error the
    temporary file is renamed to `path` (os.replace), else it is removed."""
    path = Path(path)
    tmp = _temporary(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as error:  # name the target, not the temporary file, in the message
        if error.filename in (str(tmp), tmp):
            error.filename = str(path)
        raise
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_open(path, mode: str = "w", **kwargs):
    """`open()` on a temporary file renamed to `path` when the block ends without an error."""
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())


def atomic_write_text(path, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically."""
    with atomic_open(path, "w", encoding="utf-8") as handle:
        handle.write(text)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)


def atomic_write_json(path, document) -> None:
    """Write `document` as strict JSON atomically (`jaxcrash._output.formats.strict_dumps`:
    NaN and infinities as null, NumPy values as Python ones; indented)."""
    from jaxcrash._output.formats import strict_dumps

    atomic_write_text(path, strict_dumps(document, indent=2) + "\n")


def atomic_write_table(path, table) -> None:
    """Write a pyarrow Table, or a {name: array} mapping of columns, as Parquet atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not isinstance(table, pa.Table):
        table = pa.table(table)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def atomic_write_csv(path, columns, rows, cell=None) -> None:
    """Write a CSV file atomically: a header of `columns`, then one line per row of `rows`
    (sequences in the columns' order), each value through `cell` (default
    `jaxcrash._output.formats.csv_cell`)."""
    import csv

    from jaxcrash._output.formats import csv_cell

    cell = cell or csv_cell
    with atomic_open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([cell(value) for value in row])


def check_out_folder(out, flag: str = "--out") -> Path:
    """`out` as a Path, checked before any work: it must be a folder or not exist yet, below
    a folder (`OutputError` naming it otherwise). Nothing is created."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{flag} {out} is a file: give a folder (it is created if missing)")
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{flag} {out} is inside {parent}, which is a file: give a folder")
    return out


@contextlib.contextmanager
def output_folder(out):
    """Create folder `out` (and its parents) for the block; where the block raises and `out`
    did not exist before, remove it again if nothing but temporary files is left in it."""
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield out
    except BaseException:
        if created:
            remove_if_empty(out)
        raise


def remove_if_empty(folder: Path) -> None:
    """Remove `folder` if it holds nothing but (possibly nested) empty folders and temporary
    files of these writers."""
    folder = Path(folder)
    try:
        entries = list(folder.rglob("*"))
        if any(p.is_file() and not is_temporary(p) for p in entries):
            return
        shutil.rmtree(folder)
    except OSError:
        pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    except (OverflowError, ValueError):
        return False
    return True


class OutputLock:
    """An exclusive lock on an output folder: `DIR/.lock` holding {"host", "pid", "since"} and
    any `extra` entries as JSON (a context manager; `acquire()`/`release()` also work).

    `acquire()` raises `OutputError` (one line: the folder, the holder, what to do) where
    another live process holds the lock, or one on another host (whose pid cannot be checked);
    a lock of a process on this host that is no longer running is reported on `stream`
    (default stderr) and taken over."""

    def __init__(self, folder, what: str = "jaxcrash", stream=None, extra: dict | None = None):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.what, self.stream, self.extra = what, stream, dict(extra or {})
        self.held = False
        self.record = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **self.extra,
        }

    def _create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as handle:
            handle.write(json.dumps(self.record) + "\n")
        return True

    def _read(self, path: Path):
        try:
            text = path.read_text()
            holder = json.loads(text)
            return text, holder if isinstance(holder, dict) else None
        except FileNotFoundError:
            return None, None
        except (OSError, ValueError):
            return "", None

    def acquire(self) -> OutputLock:
        for _ in range(5):
            if self._create():
                self.held = True
                return self
            text, holder = self._read(self.path)
            if text is None:  # released meanwhile: try again
                continue
            if holder is None:  # unreadable: being written now, or left half-written
                try:
                    age = time.time() - self.path.stat().st_mtime
                except FileNotFoundError:
                    continue
                if age < 10:
                    time.sleep(0.2)
                    continue
                holder = {}
            host, pid = holder.get("host"), holder.get("pid")
            stale = holder == {} or (
                host == socket.gethostname() and isinstance(pid, int) and not _alive(pid)
            )
            if not stale:
                where = f"pid {pid} on {host}" if host else "another process"
                hint = (
                    "wait for it to finish or use another --out"
                    if host == socket.gethostname()
                    else f"if no {self.what} runs there any more, delete {self.path}"
                )
                raise OutputError(f"{self.folder} is in use by {where} ({self.path}): {hint}")
            self._take_over(text, host, pid)
        raise OutputError(f"{self.folder}: cannot take the lock {self.path}: try again")

    def _take_over(self, text: str, host, pid) -> None:
        """Move the stale lock aside, and remove it only if it is the one that was judged
        stale (another process may have taken it over and locked the folder meanwhile)."""
        aside = self.path.with_name(f"{LOCK_NAME}.stale-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        moved, _ = self._read(aside)
        if moved != text:  # a fresh lock of another process: put it back
            with contextlib.suppress(OSError):
                os.link(aside, self.path)
            aside.unlink(missing_ok=True)
            return
        aside.unlink(missing_ok=True)
        who = f"pid {pid} on {host}, no longer running" if pid else "unreadable"
        print(
            f"jaxcrash: taking over the stale lock {self.path} ({who})",
            file=self.stream or sys.stderr,
            flush=True,
        )

    def release(self) -> None:
        """Remove the lock if this object holds it."""
        if not self.held:
            return
        self.held = False
        _, holder = self._read(self.path)
        if holder is not None and holder.get("pid") == self.record["pid"] and (
            holder.get("host") == self.record["host"]
        ):
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
