"""Where commands write: output paths checked before any work, and atomic writes.

Every command checks each output path it is given before it starts (SPEC 5: bad input
gets a clear error and loses nothing), with the same rules and words:

- `check_output_dir(path)`: a folder the command may create or write into. Refused: an
  empty path (`--out ""` would write into the current folder; `.` says so), a file where
  the folder should be, a folder that is not writable, and a folder that cannot be
  created (a file or an unwritable folder on the way). Nothing is created by the check.
- `check_output_file(path)`: the same for a file (a folder in its place is refused).
- `output_dir_arg` and `output_file_arg`: the same as argparse types, so a bad `--out`
  ends the command with "argument --out: ..." before anything runs.

Results are written atomically (`atomic_write`, `write_atomically`, `save_figure`): into a
temporary file in the same folder, then renamed over the target with `os.replace`, so an
interrupted or failed write leaves the earlier file (or none), never half a result.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class OutputError(ValueError):
    """An output path that cannot be used; the message names the path and the reason."""


def _given(path) -> Path:
    text = "" if path is None else os.fspath(path)
    if not text.strip():
        raise OutputError("empty path (it would write into the current folder; give . if that is meant)")
    return Path(text)


def _writable(folder: Path) -> bool:
    return os.access(folder, os.W_OK | os.X_OK)


def _creatable(path: Path) -> None:
    """`path` does not exist: its nearest existing ancestor must be a writable folder."""
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(f"cannot create {path}: {ancestor} is a file, not a folder")
    if not _writable(ancestor):
        raise OutputError(f"cannot create {path}: {ancestor} is not writable")


def check_output_dir(path) -> Path:
    """`path` as a Path if a command can write its outputs there (creating it if needed);
    OutputError saying why not. Creates nothing."""
    folder = _given(path)
    if folder.is_dir():
        if not _writable(folder):
            raise OutputError(f"{folder} is not writable")
    elif folder.exists() or folder.is_symlink():
        raise OutputError(f"{folder} is a file, not a folder")
    else:
        _creatable(folder)
    return folder


def check_output_file(path) -> Path:
    """`path` as a Path if a command can write (or append to) that file, creating its
    folder if needed; OutputError saying why not. Creates nothing."""
    file = _given(path)
    if file.is_dir():
        raise OutputError(f"{file} is a folder, not a file")
    if file.exists():
        if not os.access(file, os.W_OK):
            raise OutputError(f"{file} is not writable")
    elif file.parent.is_dir():
        if not _writable(file.parent):
            raise OutputError(f"cannot create {file}: {file.parent} is not writable")
    elif file.parent.exists():
        raise OutputError(f"cannot create {file}: {file.parent} is a file, not a folder")
    else:
        _creatable(file.parent)
    return file


def _argument_type(check):
    def parse(text: str) -> Path:
        try:
            return check(text)
        except OutputError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = check.__name__.removeprefix("check_")  # argparse names the type in some messages
    return parse


output_dir_arg = _argument_type(check_output_dir)  # an argparse type: an output folder, checked
output_file_arg = _argument_type(check_output_file)  # an argparse type: an output file, checked


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_write(path, mode: str = "w", **open_options) -> Iterator:
    """A file object to write `path` through: a temporary file next to it, renamed over
    `path` (os.replace) once the block ends without an exception, removed otherwise. An
    OSError names `path` (not the temporary file)."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    try:
        with os.fdopen(fd, mode, **open_options) as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would make shared results private
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_atomically(path, data: str | bytes) -> Path:
    """Write `data` (text as UTF-8) to `path` atomically; returns the path."""
    with atomic_write(path, "wb") as file:
        file.write(data.encode() if isinstance(data, str) else data)
    return Path(path)


def save_figure(figure, path, **options) -> Path:
    """`figure.savefig` atomically, in the format of the path's suffix (png, pdf, svg)."""
    path = Path(path)
    with atomic_write(path, "wb") as file:
        figure.savefig(file, format=path.suffix.lstrip(".") or "png", **options)
    return path
