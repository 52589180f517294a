"""Result files are written atomically: a crash or Ctrl-C never leaves a half-written file.

Every writer goes through :func:`atomic_path`, which yields a temporary path in the
target's directory and renames it over the target only once the block finished; the file is
flushed to disk before the rename and the directory after it (:func:`fsync_path`), so that
a power cut or a crash of the machine also leaves the old file or the new one, complete.
:func:`check_output_file` and :func:`check_output_directory` check an output path before any
work starts, so that a run does not fail at its end for want of a place to write, and never
replaces a directory that holds no ``summary.json`` (an earlier result of ``reproduce`` or ``bench``).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import tempfile
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np

from .config import ConfigError

#: The file every results directory of ``reproduce`` and ``bench`` holds: what marks it as one that a
#: later run may replace.
RESULT_MARKER = "summary.json"

__all__ = ["RESULT_MARKER", "atomic_path", "check_output_directory", "check_output_file", "fsync_path",
           "write_json", "write_text"]


@contextlib.contextmanager
def atomic_path(path: "str | os.PathLike[str]", suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary file path next to ``path``; move it onto ``path`` on success.

    The temporary is created (exclusively) with mode 0o666, so the kernel applies the process's
    umask and the result gets the usual permissions, without changing the umask (which is
    process-wide and would race with other threads creating files).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = _create_temporary(path, suffix or (path.suffix or ".tmp"))
    try:
        yield tmp_path
        fsync_path(tmp_path)
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise
    fsync_path(path.parent)


def fsync_path(path: "str | os.PathLike[str]", *, tree: bool = False) -> None:
    """Flush ``path`` to disk: a file's contents, or a directory's entries (with ``tree``, everything under it
    first). What makes a rename onto a result durable; a directory that cannot be opened (Windows) is skipped."""
    path = Path(path)
    if tree and path.is_dir():
        for sub in sorted(path.rglob("*")):
            if not sub.is_symlink():
                fsync_path(sub)
    if not path.is_dir():
        fd = os.open(path, os.O_RDWR if os.name == "nt" else os.O_RDONLY)  # Windows' _commit needs a writable handle
        try:
            os.fsync(fd)  # an error here (EIO) means the data is not on disk: raised
        finally:
            os.close(fd)
        return
    try:  # a directory's entries: where the platform or the file system allows it (not Windows, not every share)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def _create_temporary(path: Path, suffix: str) -> Path:
    """A new empty file ``.<name>.<random><suffix>`` beside ``path``, created with mode 0o666 & ~umask."""
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}{suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(f"could not create a temporary file beside {path}")


def write_text(path: "str | os.PathLike[str]", text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: "str | os.PathLike[str]", data: Any) -> Path:
    """``data`` as indented JSON, written atomically; numpy scalars (np.int64, np.float32, ...) as plain numbers."""
    return write_text(path, json.dumps(data, indent=2, sort_keys=False, default=_numpy_scalar) + "\n")


def _numpy_scalar(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"Object of type {type(value).__name__} is not JSON serializable")


def _check_parents(path: Path, flag: str, probe: bool = False) -> None:
    """The nearest existing parent of ``path`` is a directory (``probe``: and one this process can write in,
    for where the path's own writes, or the directories made on the way to it, go)."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"{flag} {path}: {parent} is a file, not a directory")
            if probe:
                _check_writable(parent, path, flag)
            return


def _check_writable(directory: Path, path: Path, flag: str) -> None:
    """A probe file in ``directory``, made as the run's own temporary files will be (so permissions and
    read-only mounts are found before any work), then removed."""
    try:
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".drsil-mj-write-probe-")
    except OSError as e:
        raise ConfigError(f"{flag} {path}: cannot write in {directory} ({e.strerror or e})") from None
    os.close(fd)
    os.unlink(probe)


def _check_name(path: Path, flag: str, kind: str) -> None:
    if path.name in ("", ".", ".."):
        raise ConfigError(f"{flag} must name a {kind}, got {str(path)!r}")


def check_output_file(path: "str | os.PathLike[str]", flag: str = "--out") -> Path:
    """``path`` as a file to (over)write: not a directory, and below directories (or nothing) only."""
    p = Path(path)
    _check_name(p, flag, "file")
    if p.is_dir():
        raise ConfigError(f"{flag} {p} is a directory; name the file to write")
    _check_parents(p, flag, probe=True)  # its temporary is made beside it (and missing folders on the way)
    return p


def check_output_directory(path: "str | os.PathLike[str]", flag: str = "--out", *, replaces: bool = False,
                           kind: Optional[str] = None) -> Path:
    """``path`` as a directory to write into (``replaces``: to replace as a whole).

    A run that replaces its output directory (``reproduce``, ``bench``: its ``kind``) refuses, before
    any work, a non-empty one without a :data:`RESULT_MARKER` (not an earlier result; an earlier
    result's other files go with it, named in the log), one whose ``provenance.json`` says another
    kind of run made it (``bench --out results/paper`` must not replace the reference), and the
    current directory or one above it: a mistyped ``--out`` must never delete someone's files.
    Such a run gets the path back with ``.`` and ``..`` resolved, and a symbolic link resolved to the
    directory it points to (it renames the directory by name: the link would be replaced, not followed).
    """
    p = Path(path)
    if replaces:
        if p.is_symlink():  # replace the directory it points to, by its own name; the link stays
            p = Path(os.path.realpath(p))
        if p.name in ("", ".", ".."):
            p = Path(os.path.abspath(p))
        _check_name(p, flag, "directory")
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{flag} {p} exists and is not a directory")
    # Probe where the writes go: into the directory itself (written into), beside it (replaced: the new one is
    # built beside it and renamed), or the nearest existing folder (made on the way).
    _check_parents(p, flag, probe=replaces or not p.is_dir())
    if not replaces and p.is_dir():
        _check_writable(p, p, flag)
    if replaces and p.is_dir():
        if holds_cwd(p):
            raise ConfigError(f"{flag} {p} is the current directory or above it; the run replaces its whole "
                              "output directory, so name a directory of its own (e.g. results/paper)")
        if any(p.iterdir()) and not (p / RESULT_MARKER).is_file():
            raise ConfigError(f"{flag} {p} is a non-empty directory without a {RESULT_MARKER}, so not an earlier "
                              "result; the run replaces its whole output directory, so it leaves this one alone: "
                              "name another directory, or empty this one")
        made_by = _made_by(p)
        if kind is not None and made_by is not None and made_by != kind:
            raise ConfigError(f"{flag} {p} holds the results of `drsil-mj {made_by}` (its provenance.json); this "
                              f"`drsil-mj {kind}` run would replace them: name another directory")
    return p


def holds_cwd(p: Path) -> bool:
    """Whether ``p`` is the current directory or one above it (a run must not fill or replace it)."""
    here = Path.cwd().resolve()
    return p.resolve() == here or p.resolve() in here.parents


def _made_by(directory: Path) -> Optional[str]:
    """The verb (reproduce, bench) whose command made a results directory, from its provenance.json."""
    try:
        command = json.loads((directory / "provenance.json").read_text())["command"].split()
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    if len(command) >= 2 and Path(command[0]).name == "drsil-mj" and command[1] in ("reproduce", "bench"):
        return command[1]
    return None
