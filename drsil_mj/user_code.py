"""Your own code named on the command line or in a suite file: ``MODULE:NAME`` or ``FILE.py:NAME``.

``--policy`` (evaluate, calibrate, render) names a planner this way, evaluate's ``--augmentation`` and a
suite's ``[augmentations]`` a controller's factory (drsil_mj.control.augmentation). :func:`spec_digest` is what
a stage cache keys such code by, so that an edited file is run again rather than its old results reused.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
from pathlib import Path
from typing import Any, Optional

from .config import ConfigError

__all__ = ["import_spec", "is_import_spec", "spec_parts", "spec_digest"]


def spec_parts(spec: str) -> Optional[tuple[str, str]]:
    """(module or file, name) of ``MODULE:NAME`` / ``FILE.py:NAME``, or None if ``spec`` has neither form."""
    module, sep, name = spec.rpartition(":")
    if not (sep and module and name.isidentifier()):
        return None
    if module.endswith(".py") or all(part.isidentifier() for part in module.split(".")):
        return module, name
    return None


def is_import_spec(spec: str) -> bool:
    """MODULE:NAME or FILE.py:NAME rather than a run directory (an existing directory is always a run)."""
    return spec_parts(spec) is not None and not Path(spec).is_dir()


_USER_FILES: dict[str, Any] = {}  # FILE.py specs' modules by resolved path: one per file and process, as imports are
_DIGESTS: dict[str, str] = {}  # module name -> sha256 of the source it was loaded from


def _on_path(directory: Path) -> None:
    if str(directory) not in sys.path:
        sys.path.insert(0, str(directory))


def import_spec(spec: str, flag: str, search: Optional[Path] = None) -> Any:
    """The object that ``spec`` names: ``MODULE:NAME`` (imported with ``search``, if given, then the current
    directory on the path, as ``python -m`` does) or ``FILE.py:NAME`` (that file loaded as a module named after
    it, with its directory on the path so that it can import its neighbours; a file inside a package is best
    named as MODULE:NAME). A module is loaded once per process, so a planner and a controller from one file
    share it; its neighbours are found through ``sys.path``, so two files that import neighbours of one name
    (``v1/gains.py`` and ``v2/gains.py``) share the first one loaded: give them distinct names."""
    parts = spec_parts(spec)
    if parts is None:
        raise ConfigError(f"{flag} expects MODULE:NAME or FILE.py:NAME, got {spec!r}")
    module, name = parts
    try:
        if module.endswith(".py"):
            mod = _load_file(Path(module), flag, spec)
        else:
            _on_path(Path(os.getcwd()))
            if search is not None:
                _on_path(Path(search).resolve())
            mod = importlib.import_module(module)
            if module not in _DIGESTS:  # the source as it was when imported (best effort: read right after)
                _DIGESTS[module] = _file_digest(Path(getattr(mod, "__file__", None) or ""))
    except ConfigError:
        raise
    except Exception as e:  # the user's module failed to import: say which flag, and why
        raise ConfigError(f"{flag} {spec}: importing {module} failed: {type(e).__name__}: {e}") from e
    if not hasattr(mod, name):
        public = sorted(n for n in vars(mod) if not n.startswith("_"))
        raise ConfigError(f"{flag} {spec}: {module} has no {name!r} (it has: {', '.join(public) or 'nothing public'})")
    return getattr(mod, name)


def _file_digest(path: Path) -> str:
    """sha256 of a module's source file read now ("" where there is none, e.g. a built-in module)."""
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""


def _load_file(path: Path, flag: str, spec: str) -> Any:
    """The module of a FILE.py spec: its bytes read once, hashed and run, so that the digest is of the code run."""
    if not path.is_file():
        raise ConfigError(f"{flag} {spec}: {path} is not a file")
    resolved = path.resolve()
    mod = _USER_FILES.get(str(resolved))
    if mod is not None:
        return mod
    _on_path(resolved.parent)
    loaded = sys.modules.get(path.stem)
    if getattr(loaded, "__file__", None) and Path(loaded.__file__).resolve() == resolved:
        mod = loaded  # already imported as MODULE:NAME
        _DIGESTS.setdefault(mod.__name__, _file_digest(resolved))
    else:  # named after the file where that name is free (the trajectory records module.name)
        mod_name = path.stem if loaded is None else f"_drsil_mj_user_{len(_USER_FILES)}_{path.stem}"
        source = resolved.read_bytes()
        found = importlib.util.spec_from_file_location(mod_name, resolved)
        mod = importlib.util.module_from_spec(found)
        sys.modules[mod_name] = mod  # dataclasses and pickling look their module up there
        try:
            exec(compile(source, str(resolved), "exec"), mod.__dict__)
        except BaseException:
            del sys.modules[mod_name]
            raise
        _DIGESTS[mod_name] = hashlib.sha256(source).hexdigest()
    _USER_FILES[str(resolved)] = mod
    return mod


def spec_digest(spec: str, flag: str, search: Optional[Path] = None) -> str:
    """sha256 of the source that ``spec``'s module was loaded from in this process (the FILE.py's bytes as run, or
    the module's file as imported): an edit is a new digest in the next process. What that file imports is not
    part of it."""
    import_spec(spec, flag, search)  # loaded (once per process) and checked
    module = spec_parts(spec)[0]
    if module.endswith(".py"):
        module = _USER_FILES[str(Path(module).resolve())].__name__
    digest = _DIGESTS.get(module, "")
    if not digest:
        raise ConfigError(f"{flag} {spec}: its source file cannot be read, so its results cannot be keyed by it")
    return digest
