"""Result files are written atomically: a crash or Ctrl-C never leaves a half-written file.

Every writer goes through :func:`atomic_path`, which yields a temporary path in the
target's directory and renames it over the target only once the block finished.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path
from typing import Any, Iterator

__all__ = ["atomic_path", "write_json", "write_text"]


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
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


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
    return write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")
