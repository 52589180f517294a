"""Resumable, atomically written pipeline stages.

A stage is a named computation with JSON-able inputs. Its output directory is
``CACHE/<name>-<key>`` where the key hashes the inputs and the code (the package version
and a hash of its source files): a finished stage is reused whenever the same inputs come
again with the same code, so an interrupted run resumes where it stopped. A stage writes
into a temporary sibling directory that is renamed into place only once the stage has
finished, so an interruption never leaves a half-written stage behind; ``stage.json``
records the inputs and the wall time.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import platform
import shutil
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterator

from .io import check_cache_directory, check_output_directory

__all__ = ["StageCache", "code_version", "provenance", "replace_directory", "write_directory"]


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """The package version and a hash of its source: a stage is reused only with the same code."""
    from . import __version__

    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return f"{__version__}+{h.hexdigest()[:12]}"


class StageCache:
    """A directory of finished stages."""

    def __init__(self, root: "str | os.PathLike[str]", log: Callable[[str], None] = print) -> None:
        self.root = Path(root)
        self.log = log
        self.timings: dict[str, float] = {}

    @classmethod
    def for_results(cls, out: "str | os.PathLike[str]", cache: "str | os.PathLike[str] | None", kind: str,
                    log: Callable[[str], None] = print) -> tuple[Path, "StageCache"]:
        """The checked output directory of a ``kind`` run that replaces it (reproduce, bench), and its stage
        cache: ``cache``, or by default ``<out>/../.cache/<out name>``; both checked before any work."""
        out = check_output_directory(out, replaces=True, kind=kind)
        if cache is not None:
            check_cache_directory(cache, out)
        return out, cls(Path(cache) if cache is not None else out.parent / ".cache" / out.name, log=log)

    def key(self, name: str, inputs: dict[str, Any]) -> str:
        blob = json.dumps({"name": name, "inputs": inputs, "code": code_version()}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def run(self, name: str, inputs: dict[str, Any], fn: Callable[[Path], None]) -> Path:
        """Return the stage's directory, computing it with ``fn(tmp_dir)`` unless already done."""
        key = self.key(name, inputs)
        final = self.root / f"{name}-{key}"
        if (final / "stage.json").is_file():
            self.log(f"[{name}] reusing {final}")
            self.timings[name] = 0.0
            return final
        t0 = time.perf_counter()
        with _scratch(self.root / f".{name}-{key}.tmp-{os.getpid()}") as tmp:
            fn(tmp)
            elapsed = time.perf_counter() - t0
            (tmp / "stage.json").write_text(json.dumps({"name": name, "key": key, "inputs": inputs,
                                                        "wall_s": elapsed}, indent=2, default=str))
            if final.exists():  # a concurrent run finished it first
                shutil.rmtree(tmp)
            else:
                os.replace(tmp, final)
        self.timings[name] = elapsed
        self.log(f"[{name}] done in {elapsed:.1f} s")
        return final


def write_directory(out: "str | os.PathLike[str]", write: Callable[[Path], None],
                    log: Callable[[str], None] = print, kind: "str | None" = None) -> list[str]:
    """Build a results directory with ``write(tmp)`` aside, then move it onto ``out`` at once.

    An interruption leaves ``out`` as it was (the partial directory is removed). Returns (and
    logs, if any) what :func:`replace_directory` returns: the names an earlier ``out`` held that
    this one does not. ``kind`` ("reproduce", "bench") is the run's, so that it does not replace
    another kind's results (:func:`~drsil_mj.io.check_output_directory`).
    """
    out = check_output_directory(out, replaces=True, kind=kind)  # as at the run's start: again before replacing
    with _scratch(out.with_name(f".{out.name}.tmp-{os.getpid()}")) as tmp:
        write(tmp)
        dropped = replace_directory(tmp, out)
    if dropped:
        them = "them" if len(dropped) > 1 else "it"
        log(f"replaced the earlier {out}; removed with it, as this run does not make {them}: {', '.join(dropped)}")
    return dropped


@contextlib.contextmanager
def _scratch(tmp: Path) -> Iterator[Path]:
    """A fresh, empty directory ``tmp`` (parents made), removed if the block raises (Ctrl-C included)."""
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def replace_directory(src: Path, dst: Path) -> list[str]:
    """Move the finished directory ``src`` onto ``dst`` (replacing it) with two renames.

    At every instant either the old or the new complete directory exists under ``dst``
    (or, between the renames, under ``dst``'s backup name): never a half-written one.
    The whole old directory goes, so nothing of an earlier run can pass for this one's;
    returns the sorted names of its entries that ``src`` does not have (for the caller to say so).
    """
    dst, src = Path(dst), Path(src)
    backup = dst.with_name(f".{dst.name}.old-{os.getpid()}")
    dropped = sorted({p.name for p in dst.iterdir()} - {p.name for p in src.iterdir()}) if dst.is_dir() else []
    if dst.exists():
        os.replace(dst, backup)
    os.replace(src, dst)
    if backup.exists():
        shutil.rmtree(backup)
    return dropped


def provenance(command: "str | None" = None) -> dict[str, Any]:
    """What made a results directory: the command (default: this process's) and the package versions."""
    versions = {"python": sys.version.split()[0], "platform": platform.platform(), "machine": platform.machine()}
    for pkg in ("drsil-mj", "numpy", "scipy", "torch", "mujoco", "dm-control", "control", "pot", "matplotlib",
                "imageio", "imageio-ffmpeg"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    return {"command": command or " ".join(sys.argv), "versions": versions}
