"""Atomic file writes: a temporary file in the target's folder, synced, then renamed over it.

A reader (or a crash) never sees a half-written file: either the previous file or the new
one is there. On an exception the temporary file is removed and the target is untouched.
Every facesynth writer of JSON, NPY, PLY, WAV, PNG... goes through these helpers.

Two levels:

- :func:`atomic_path` / :func:`atomic_open` and the one-liners :func:`write_bytes`,
  :func:`write_text`, :func:`write_json` replace one file.
- :class:`Staged` replaces several files together: each is written to its own temporary
  file, and only when all are written are they renamed into place, in the order staged.

Temporary names are ``.<stem>.tmp-<pid>-<n><suffix>`` (the suffix is kept, because tools such
as ``np.save`` or ``cv2.imwrite`` choose the format from it), so they are hidden and never
mistaken for real output.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import IO, Any

_counter = itertools.count()


def temp_path_for(path: str | os.PathLike[str]) -> Path:
    """A fresh hidden temporary name in the folder of ``path``, with the same suffix.

    Examples
    --------
    >>> p = temp_path_for("frames/000001.exr")
    >>> p.parent.as_posix(), p.suffix, p.name.startswith(".000001.tmp-")
    ('frames', '.exr', True)
    """
    target = Path(path)
    return target.with_name(f".{target.stem}.tmp-{os.getpid()}-{next(_counter)}{target.suffix}")


def replace_folder(staging: str | os.PathLike[str], target: str | os.PathLike[str], *, replace: bool) -> None:
    """Moves the fully written folder ``staging`` to ``target``.

    With ``replace``, the folder at ``target`` is first renamed aside and removed only once the
    new one is in place, so a crash leaves one of the two whole, never a mix. Without it,
    ``target`` must be absent or an empty folder.
    """
    staging, target = Path(staging), Path(target)
    if replace:
        trash = temp_path_for(target)
        os.rename(target, trash)
        os.rename(staging, target)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.rename(staging, target)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    # Makes the rename durable; some file systems cannot sync a folder, and the data is
    # already safe by then, so failing here is not an error.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _discard(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        path.unlink()


def commit(temp: str | os.PathLike[str], path: str | os.PathLike[str]) -> None:
    """Syncs ``temp`` to disk and renames it over ``path`` (same folder)."""
    temp, path = Path(temp), Path(path)
    _fsync_file(temp)
    os.replace(temp, path)
    _fsync_folder(path.parent)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yields a temporary path to write ``path`` by name; replaces ``path`` on success.

    For tools that write to a file name (``np.save``, ``trimesh.Trimesh.export``,
    ``cv2.imwrite``...). If the block raises, or leaves no file at the temporary path, the
    target is untouched and nothing is left behind.

    Examples
    --------
    >>> import numpy as np, tempfile
    >>> folder = tempfile.mkdtemp()
    >>> with atomic_path(f"{folder}/poses.npy") as tmp:
    ...     np.save(tmp, np.eye(4))
    >>> np.load(f"{folder}/poses.npy").shape
    (4, 4)
    """
    target = Path(path)
    temp = temp_path_for(target)
    try:
        yield temp
        if not temp.exists():
            raise FileNotFoundError(f"{target}: the writer left no file at {temp.name}")
        commit(temp, target)
    except BaseException:
        _discard(temp)
        raise


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike[str], mode: str = "w", *, encoding: str | None = "utf-8"
) -> Iterator[IO[Any]]:
    """Opens a temporary file for writing; on success it replaces ``path``.

    Parameters
    ----------
    path : str or os.PathLike
        The file to replace.
    mode : {'w', 'wb'}, optional
        Text or binary.
    encoding : str or None, optional
        For text mode (default UTF-8).

    Examples
    --------
    >>> import tempfile
    >>> folder = tempfile.mkdtemp()
    >>> with atomic_open(f"{folder}/note.txt") as f:
    ...     _ = f.write("hello")
    >>> Path(folder, "note.txt").read_text()
    'hello'
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb', got {mode!r}")
    with atomic_path(path) as temp:
        if mode == "wb":
            with open(temp, "xb") as fb:
                yield fb
        else:
            with open(temp, "x", encoding=encoding, newline="") as ft:
                yield ft


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Replaces ``path`` with ``data``, atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Replaces ``path`` with ``text`` (UTF-8), atomically."""
    with atomic_open(path, "w") as f:
        f.write(text)


def to_json(obj: Any, *, indent: int | None = 2) -> str:
    """``obj`` as strict JSON text (no NaN or inf), with a trailing newline.

    Raises
    ------
    ValueError
        If ``obj`` holds something JSON cannot represent.
    """
    try:
        return json.dumps(obj, indent=indent, allow_nan=False, ensure_ascii=False) + "\n"
    except (TypeError, ValueError) as err:
        raise ValueError(f"cannot be stored as JSON: {err}") from None


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2) -> None:
    """Replaces ``path`` with ``obj`` as JSON, atomically. NaN and inf are refused.

    Examples
    --------
    >>> import tempfile, json
    >>> folder = tempfile.mkdtemp()
    >>> write_json(f"{folder}/a.json", {"fps": 25.0})
    >>> json.loads(Path(folder, "a.json").read_text())
    {'fps': 25.0}
    """
    write_text(path, to_json(obj, indent=indent))


class Staged:
    """Several files replaced together.

    Write each file to the temporary path that :meth:`path_for` returns; :meth:`commit`
    then syncs them and renames them into place in the order they were staged. Leaving
    the ``with`` block without committing (e.g. by an exception) removes every temporary
    file, so the folder keeps its previous state.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> with Staged() as staged:
    ...     _ = staged.path_for(folder / "a.txt").write_text("a")
    ...     _ = staged.path_for(folder / "b.txt").write_text("b")
    ...     staged.commit()
    >>> sorted(p.name for p in folder.iterdir())
    ['a.txt', 'b.txt']
    """

    def __init__(self) -> None:
        self._pending: dict[Path, Path] = {}

    def path_for(self, path: str | os.PathLike[str]) -> Path:
        """The temporary path to write ``path`` to (the same one if asked again)."""
        target = Path(path)
        if target not in self._pending:
            self._pending[target] = temp_path_for(target)
        return self._pending[target]

    def staged(self, path: str | os.PathLike[str]) -> Path | None:
        """The temporary path staged for ``path``, if any."""
        return self._pending.get(Path(path))

    @property
    def targets(self) -> list[Path]:
        """The files that :meth:`commit` will replace, in order."""
        return list(self._pending)

    def commit(self) -> None:
        """Renames every staged file into place, in the order staged."""
        for target, temp in self._pending.items():
            if not temp.exists():
                raise FileNotFoundError(f"{target}: nothing was written to its temporary file")
        folders: set[Path] = set()
        for target, temp in list(self._pending.items()):
            _fsync_file(temp)
        for target, temp in list(self._pending.items()):
            os.replace(temp, target)
            del self._pending[target]
            folders.add(target.parent)
        for folder in folders:
            _fsync_folder(folder)

    def discard(self) -> None:
        """Removes every staged temporary file."""
        for temp in self._pending.values():
            _discard(temp)
        self._pending.clear()

    def __enter__(self) -> Staged:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.discard()
