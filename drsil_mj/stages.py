"""Resumable, atomically written pipeline stages.

A stage is a named computation with JSON-able inputs. Its output directory is
``CACHE/<name>-<key>`` where the key hashes the inputs and the code (the package version
and a hash of its source files): a finished stage is reused whenever the same inputs come
again with the same code, so an interrupted run resumes where it stopped. A stage writes
into a temporary sibling directory that is renamed into place only once the stage has
finished, so an interruption never leaves a half-written stage behind; ``stage.json``
records the inputs, the wall time and a SHA-256 of every file the stage wrote. A stage is
reused only when its files still have those digests: a damaged or edited one (a truncated
file, a hand-edited metrics.json, an unreadable stage.json) is said so and computed again.

One run at a time uses a cache: a second run on the same cache is refused while the first
holds its lock (:meth:`StageCache.locked`). Temporaries left by a run that was killed
(SIGKILL, a power cut) are removed by the next run; a results directory that such a run had
moved aside is put back.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import platform
import re
import shutil
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterator

from .config import ConfigError
from .io import check_output_directory, fsync_path, holds_cwd

__all__ = ["StageCache", "check_cache_directory", "code_version", "computing_versions", "file_digest", "provenance",
           "replace_directory", "write_directory"]


def file_digest(path: "str | os.PathLike[str]") -> str:
    """SHA-256 of a file's bytes (hex)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _digests(directory: Path) -> dict[str, str]:
    """{relative path: SHA-256} of every file under ``directory`` but stage.json."""
    return {str(f.relative_to(directory)): file_digest(f) for f in sorted(directory.rglob("*"))
            if f.is_file() and f.name != "stage.json"}


def _damage(final: Path) -> "str | None":
    """Why a finished stage directory cannot be reused (None: it can)."""
    try:
        recorded = json.loads((final / "stage.json").read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"its stage.json does not list its files' digests ({type(e).__name__})"
    found = _digests(final)
    for name in sorted(set(recorded) | set(found)):
        if name not in found:
            return f"{name} is missing"
        if name not in recorded:
            return f"{name} was not written by the stage"
        if found[name] != recorded[name]:
            return f"{name} differs from what the stage wrote"
    return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # (POSIX only: sweep_stale does nothing elsewhere)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def sweep_stale(directory: Path, pattern: str, log: Callable[[str], None] = print) -> None:
    """Remove ``directory``'s temporaries whose names match ``pattern`` (a regular expression with groups
    ``stem``, ``kind`` and ``pid``: ``<stem>.<kind>-<pid>``, kind ``tmp`` or ``old``) made by processes that no
    longer run, and put back a results directory ``.<name>.old-<pid>`` that such a process had moved aside (or
    remove it, if ``<name>`` is there again). Called under the cache's lock, before the run makes anything of
    its own: an entry with this process's id is a leftover too (a container's run has the same pid every time)."""
    if os.name != "posix" or not directory.is_dir():
        return
    for p in directory.iterdir():
        m = re.fullmatch(pattern, p.name)
        if m is None or (int(m["pid"]) != os.getpid() and _alive(int(m["pid"]))):
            continue
        if m["kind"] == "tmp":
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        else:
            original = directory / m["stem"][1:]
            if original.exists():
                shutil.rmtree(p, ignore_errors=True)
            else:
                os.replace(p, original)
                log(f"put back {original}, which an interrupted run (pid {m['pid']}) had moved aside")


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


#: The packages whose versions can change a stage's numbers (keyed with the code: an upgrade computes again).
COMPUTING_PACKAGES = ("numpy", "scipy", "torch", "mujoco", "control", "pot")


@functools.lru_cache(maxsize=1)
def computing_versions() -> dict[str, str]:
    """Python's and COMPUTING_PACKAGES' versions, as provenance.json reports them."""
    versions = {"python": sys.version.split()[0]}
    for pkg in COMPUTING_PACKAGES:
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    return versions


_KEY_HEX = 16  # hex digits of a stage's key: its folder is <name>-<key>
_STAGE_FOLDER = re.compile(rf".+-[0-9a-f]{{{_KEY_HEX}}}")


def check_cache_directory(cache: "str | os.PathLike[str]", out: Path) -> Path:
    """A stage cache for a run that replaces ``out``: a directory path, and not ``out`` or inside it (the
    cache would go with the replaced directory, and its files would bar the replacement). Nor the current
    directory or one above it, nor a folder that holds files but is not a stage cache (neither the ``.lock`` of
    a run nor a ``<stage>-<key>`` folder): the stage folders would land among someone's files, and the cache is
    a folder to delete whenever one likes."""
    c = check_output_directory(cache, "--cache")
    if c.resolve() == out.resolve() or out.resolve() in c.resolve().parents:
        raise ConfigError(f"--cache {c} lies inside --out {out}, which the run replaces as a whole; put the cache "
                          "elsewhere (default: <out>/../.cache/<out name>)")
    if holds_cwd(c):
        raise ConfigError(f"--cache {c} is the current directory or above it; name a folder of the cache's own "
                          "(default: <out>/../.cache/<out name>)")
    if c.is_dir() and any(c.iterdir()) and not _is_stage_cache(c):
        raise ConfigError(f"--cache {c} holds files but is not a stage cache (no .lock, no <stage>-<key> folder); "
                          "name a new or empty folder, or an earlier run's cache")
    return c


def _is_stage_cache(directory: Path) -> bool:
    """Whether ``directory`` holds what a run's stage cache holds: its lock, or a stage folder."""
    return (directory / ".lock").is_file() or any(
        p.is_dir() and _STAGE_FOLDER.fullmatch(p.name) for p in directory.iterdir())


class StageCache:
    """A directory of finished stages."""

    def __init__(self, root: "str | os.PathLike[str]", log: Callable[[str], None] = print) -> None:
        self.root = Path(root)
        self.log = log
        # Wall seconds per stage name, summed over the stages of that name (a suite runs many "train" and
        # "evaluate" stages); a reused stage adds 0.
        self.timings: dict[str, float] = {}
        self.out: "Path | None" = None  # the results directory of the run (for_results), swept under the lock

    @classmethod
    def for_results(cls, out: "str | os.PathLike[str]", cache: "str | os.PathLike[str] | None", kind: str,
                    log: Callable[[str], None] = print) -> tuple[Path, "StageCache"]:
        """The checked output directory of a ``kind`` run that replaces it (reproduce, bench), and its stage
        cache: ``cache``, or by default ``<out>/../.cache/<out name>``; both checked before any work."""
        given = Path(out)
        out = check_output_directory(out, replaces=True, kind=kind)
        if cache is not None:
            check_cache_directory(cache, out)
        beside = given if given.is_symlink() else out  # a linked --out keeps its cache beside the link
        stages = cls(Path(cache) if cache is not None else beside.parent / ".cache" / beside.name, log=log)
        stages.out = out
        return out, stages

    @contextlib.contextmanager
    def locked(self) -> Iterator["StageCache"]:
        """Hold the cache for this run: another run on it (and so, by default, on the same --out) is refused
        at once instead of racing for its stages and results. Also sweeps what killed runs left in it."""
        self.root.mkdir(parents=True, exist_ok=True)
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            fcntl = None
        with open(self.root / ".lock", "a+") as f:
            held = False
            try:
                if fcntl is not None:
                    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                    held = True
            except BlockingIOError:
                raise ConfigError(f"another drsil-mj run is using the stage cache {self.root} (and its --out); "
                                  "wait for it to finish, or give this run another --out or --cache") from None
            except OSError as e:  # a filesystem without flock (NFS -o nolock, Lustre): run unlocked
                self.log(f"the stage cache {self.root} is not locked ({e.strerror or e}): do not start another "
                         "run on it until this one ends")
            try:
                sweep_stale(self.root, r"(?P<stem>\..+-[0-9a-f]{16})\.(?P<kind>tmp)-(?P<pid>[0-9]+)", self.log)
                if self.out is not None:
                    name = re.escape(self.out.name)
                    sweep_stale(self.out.parent, rf"(?P<stem>\.{name})\.(?P<kind>tmp|old)-(?P<pid>[0-9]+)", self.log)
                yield self
            finally:
                if held:
                    fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def key(self, name: str, inputs: dict[str, Any]) -> str:
        blob = json.dumps({"name": name, "inputs": inputs, "code": code_version(), "versions": computing_versions()},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:_KEY_HEX]

    def run(self, name: str, inputs: dict[str, Any], fn: Callable[[Path], None]) -> Path:
        """Return the stage's directory, computing it with ``fn(tmp_dir)`` unless already done."""
        key = self.key(name, inputs)
        final = self.root / f"{name}-{key}"
        if final.exists():
            damage = _damage(final)
            if damage is None:
                self.log(f"[{name}] reusing {final}")
                self.timings.setdefault(name, 0.0)
                return final
            self.log(f"[{name}] not reusing {final}: {damage}; computing it again")
            shutil.rmtree(final)
        t0 = time.perf_counter()
        with _scratch(self.root / f".{name}-{key}.tmp-{os.getpid()}") as tmp:
            fn(tmp)
            elapsed = time.perf_counter() - t0
            (tmp / "stage.json").write_text(json.dumps({"name": name, "key": key, "inputs": inputs,
                                                        "wall_s": elapsed, "files": _digests(tmp)},
                                                       indent=2, default=str))
            if final.exists():  # a concurrent run finished it first (possible only where the cache is not locked)
                shutil.rmtree(tmp)
            else:
                os.replace(tmp, final)
        self.timings[name] = self.timings.get(name, 0.0) + elapsed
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
    if backup.exists():  # left by an earlier process with this pid (a container's run has the same one)
        shutil.rmtree(backup)
    fsync_path(src, tree=True)  # its files and folders on disk before the rename names them
    if dst.exists():
        os.replace(dst, backup)
    try:
        os.replace(src, dst)
    except BaseException:  # Ctrl-C between the renames, or dst made meanwhile: the old directory goes back
        if backup.exists() and not dst.exists():
            os.replace(backup, dst)
        raise
    fsync_path(dst.parent)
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
