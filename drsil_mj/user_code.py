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


def import_spec(spec: str, flag: str) -> Any:
    """The object that ``spec`` names: ``MODULE:NAME`` (imported with the current directory on the path, as
    ``python -m`` does) or ``FILE.py:NAME`` (that file loaded as a module named after it, with its directory on
    the path so that it can import its neighbours; a file inside a package is best named as MODULE:NAME). A
    module is loaded once per process, so a planner and a controller from one file share it."""
    parts = spec_parts(spec)
    if parts is None:
        raise ConfigError(f"{flag} expects MODULE:NAME or FILE.py:NAME, got {spec!r}")
    module, name = parts
    try:
        if module.endswith(".py"):
            path = Path(module)
            if not path.is_file():
                raise ConfigError(f"{flag} {spec}: {path} is not a file")
            key = str(path.resolve())
            mod = _USER_FILES.get(key)
            if mod is None:
                if str(path.resolve().parent) not in sys.path:
                    sys.path.insert(0, str(path.resolve().parent))
                loaded = sys.modules.get(path.stem)
                same = getattr(loaded, "__file__", None) and Path(loaded.__file__).resolve() == path.resolve()
                if same:  # already imported as MODULE:NAME
                    mod = loaded
                else:  # named after the file where that name is free (the trajectory records module.name)
                    mod_name = path.stem if loaded is None else f"_drsil_mj_user_{len(_USER_FILES)}_{path.stem}"
                    found = importlib.util.spec_from_file_location(mod_name, path)
                    mod = importlib.util.module_from_spec(found)
                    sys.modules[mod_name] = mod  # dataclasses and pickling look their module up there
                    try:
                        found.loader.exec_module(mod)
                    except BaseException:
                        del sys.modules[mod_name]
                        raise
                _USER_FILES[key] = mod
        else:
            if os.getcwd() not in sys.path:
                sys.path.insert(0, os.getcwd())
            mod = importlib.import_module(module)
    except ConfigError:
        raise
    except Exception as e:  # the user's module failed to import: say which flag, and why
        raise ConfigError(f"{flag} {spec}: importing {module} failed: {type(e).__name__}: {e}") from e
    if not hasattr(mod, name):
        public = sorted(n for n in vars(mod) if not n.startswith("_"))
        raise ConfigError(f"{flag} {spec}: {module} has no {name!r} (it has: {', '.join(public) or 'nothing public'})")
    return getattr(mod, name)


def spec_digest(spec: str, flag: str) -> str:
    """sha256 of the source file behind ``spec`` (the FILE.py, or the module's file): an edit is a new digest.
    What that file imports is not part of it."""
    parts = spec_parts(spec)
    if parts is None:
        raise ConfigError(f"{flag} expects MODULE:NAME or FILE.py:NAME, got {spec!r}")
    module = parts[0]
    if module.endswith(".py"):
        path = Path(module)
    else:
        import_spec(spec, flag)  # imported (and checked) first, so that its file is known
        path = Path(getattr(sys.modules[module], "__file__", None) or "")
    if not path.is_file():
        raise ConfigError(f"{flag} {spec}: its source file {path} cannot be read")
    return hashlib.sha256(path.read_bytes()).hexdigest()
