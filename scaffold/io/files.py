"""Writing files whole or not at all, alone or as a set.

Every file the program writes goes through :class:`OutputSet` (or :func:`atomic_write`, a set of
one): the data goes to a temporary file beside each target, and the targets are replaced only
when all of them finished, together, with SIGINT and SIGTERM held off for the few renames. An
error or a Ctrl-C on the way leaves no partial file and leaves earlier files of those names
untouched. A read-only existing file is refused, not replaced; a writable one keeps its mode.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import stat
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def check_writable(path: str | os.PathLike) -> Path:
    """Refuse a target that cannot be written whole: a missing folder, a folder in its place,
    or a read-only existing file. Returns the path."""
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"cannot write {target}: folder {folder} does not exist")
    if target.is_dir():
        raise ValueError(f"cannot write {target}: it is a folder; name a file")
    if target.exists() and (
        not os.access(target, os.W_OK) or not target.stat().st_mode & stat.S_IWUSR
    ):
        raise ValueError(
            f"cannot write {target}: the existing file is read-only (remove it or choose "
            "another name)"
        )
    return target


class OutputSet:
    """Files that appear together or not at all; use through :func:`output_set`."""

    def __init__(self) -> None:
        self._pending: list[tuple[str, Path]] = []

    @contextlib.contextmanager
    def open(self, path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
        """A temporary file beside ``path``, to be renamed onto it when the set commits.

        Parameters
        ----------
        path : path-like
            Destination (checked by :func:`check_writable`).
        mode : {'wb', 'w'}
            Binary or text (UTF-8) mode.
        """
        if mode not in ("wb", "w"):
            raise ValueError(f"mode {mode!r} is not supported; expected 'wb' or 'w'")
        target = check_writable(path)
        if any(t.resolve() == target.resolve() for _, t in self._pending):
            raise ValueError(f"cannot write {target} twice in one set of outputs")
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
        self._pending.append((tmp, target))
        if target.exists():
            os.chmod(tmp, stat.S_IMODE(target.stat().st_mode))  # keep the file's mode
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        text = {"encoding": "utf-8", "newline": "\n"} if mode == "w" else {}
        with os.fdopen(fd, mode, **text) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())

    def _discard(self) -> None:
        for tmp, _ in self._pending:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        self._pending.clear()

    def _commit(self) -> None:
        with _signals_held():
            for _, target in self._pending:
                check_writable(target)  # it may have changed while the data was computed
            done = []  # (target, its backup or None where it is new), each about to be renamed
            backups = []
            try:
                for tmp, target in self._pending:
                    backup = None
                    if target.exists():
                        backup = tmp[: -len(".part")] + ".old"  # unique name: mkstemp's
                        backups.append(backup)
                        try:
                            os.link(target, backup)
                        except OSError:  # a file system without hard links
                            shutil.copy2(target, backup)
                    done.append((target, backup))  # before: the rename may be cut short
                    os.replace(tmp, target)
            except BaseException:
                for target, backup in reversed(done):  # put the earlier files back
                    if backup is None:
                        with contextlib.suppress(FileNotFoundError):
                            os.unlink(target)
                    else:
                        os.replace(backup, target)
                raise
            finally:
                for backup in backups:
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(backup)
        self._pending.clear()


@contextlib.contextmanager
def output_set() -> Iterator[OutputSet]:
    """Write several files as one unit: all replace their targets when the block succeeds, none
    if it fails or is interrupted (including during the renames).

    Examples
    --------
    >>> with output_set() as out:  # doctest: +SKIP
    ...     with out.open("part.stl") as fh:
    ...         fh.write(data)
    ...     with out.open("part.json", "w") as fh:
    ...         fh.write(text)
    """
    files = OutputSet()
    try:
        yield files
        files._commit()
    finally:
        files._discard()


@contextlib.contextmanager
def _signals_held():
    """Hold SIGINT and SIGTERM for the block: one that arrives is acted on when it ends (by the
    handler that was in place), so a few renames are never cut in half. Python runs signal
    handlers in the main thread only; elsewhere the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []

    def hold(signum, frame):
        caught.append(signum)

    # a handler installed outside Python (getsignal: None) cannot be put back; leave it be
    ours = [s for s in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(s) is not None]
    previous = {s: signal.signal(s, hold) for s in ours}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if caught:
            handler = previous[caught[0]]
            if callable(handler):
                handler(caught[0], None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(caught[0])


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside ``path``; rename it onto ``path`` when the block succeeds.

    Parameters
    ----------
    path : path-like
        Destination. Its folder must exist; an existing file must be writable.
    mode : {'wb', 'w'}
        Binary or text (UTF-8) mode.
    """
    with output_set() as files, files.open(path, mode) as fh:
        yield fh


def _json_default(obj: Any):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def json_text(data: Any) -> str:
    """``data`` as indented JSON text with a final newline; NumPy scalars and arrays converted."""
    return json.dumps(data, indent=2, default=_json_default, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` as indented JSON, atomically (see :func:`json_text`)."""
    text = json_text(data)
    with atomic_write(path, "w") as fh:
        fh.write(text)
    return Path(path)
