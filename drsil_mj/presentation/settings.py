"""Configuration from files and ``--set section.field=value`` flags, validated up front.

A settings file is JSON or TOML with one table per section; every section is a
frozen config of the package, so an unknown key or a bad value is rejected (with
the field's name and allowed range) before any work starts:

    [uav]            # drsil_mj.plant.uav.UAVConfig
    psi_0 = 0.0
    [timing]         # drsil_mj.timing.TimingConfig
    [task]           # drsil_mj.task.TaskConfig
    [expert]         # drsil_mj.planner.expert.ExpertConfig
    [uncertainty]    # drsil_mj.plant.uncertainty.UncertaintyConfig
    [demos]          # drsil_mj.demos.DemoConfig
    [l1]             # drsil_mj.control.l1_drac.L1Config
    [train]          # drsil_mj.learning.train.TrainConfig
    [mujoco]         # drsil_mj.plant.mujoco.MujocoConfig
    [rho]            # drsil_mj.evaluation.l1_bound.RhoConfig (drsil-mj calibrate)
    [reproduce]      # drsil_mj.reproduce.ReproduceConfig
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any, Iterable, Mapping

from ..config import Config, ConfigError, periods_ratio

__all__ = ["load_settings", "parse_overrides", "build", "merge", "refuse_unread", "CONFIG_HELP"]

CONFIG_HELP = "settings file (TOML if it ends in .toml, JSON otherwise), one table per section"
"""The help text of every verb's --config."""


def _sections() -> dict[str, type[Config]]:
    """Section name -> its config class (imported here, lazily, to keep the CLI's start-up light)."""
    from ..control.l1_drac import L1Config
    from ..demos import DemoConfig
    from ..evaluation.l1_bound import RhoConfig
    from ..learning.train import TrainConfig
    from ..planner.expert import ExpertConfig
    from ..plant.mujoco import MujocoConfig
    from ..plant.uav import UAVConfig
    from ..plant.uncertainty import UncertaintyConfig
    from ..reproduce import ReproduceConfig
    from ..task import TaskConfig
    from ..timing import TimingConfig

    return {
        "uav": UAVConfig, "timing": TimingConfig, "task": TaskConfig, "expert": ExpertConfig,
        "uncertainty": UncertaintyConfig, "demos": DemoConfig, "l1": L1Config, "train": TrainConfig,
        "mujoco": MujocoConfig, "rho": RhoConfig, "reproduce": ReproduceConfig,
    }


def load_settings(path: "str | Path | None") -> dict[str, dict[str, Any]]:
    """Read a JSON or TOML settings file into {section: {field: value}}."""
    if path is None:
        return {}
    p = Path(path)
    if not p.is_file():
        what = "is a directory" if p.is_dir() else "is not a regular file" if p.exists() else "does not exist"
        raise ConfigError(f"settings file (--config) {p} {what}; it must be a .toml or .json file")
    toml = p.suffix.lower() == ".toml"
    try:
        text = p.read_text(encoding="utf-8")
        data = tomllib.loads(text) if toml else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
        how = "TOML" if toml else "JSON (a file whose name does not end in .toml is read as JSON)"
        raise ConfigError(f"settings file {p} does not parse as {how}: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"settings file {p} must hold a table of sections")
    return data


def parse_overrides(items: Iterable[str]) -> dict[str, dict[str, Any]]:
    """``section.field=value`` strings (value parsed as JSON where it parses) -> nested dict.

    A field of a nested config takes one more dot: ``reproduce.rho.n_samples=50``, ``train.policy.dtype=float64``.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set expects section.field=value, got {item!r}")
        key, raw = item.split("=", 1)
        section, *path = key.split(".")
        if not all(path):
            raise ConfigError(f"--set expects section.field=value, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        table = out.setdefault(section, {})
        for name in path[:-1]:
            table = table.setdefault(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"--set {item!r}: {key.rsplit('.', 1)[0]} was given a value, not a table")
        table[path[-1]] = value
    return out


def build(settings: Mapping[str, Mapping[str, Any]]) -> dict[str, Config]:
    """One validated config per known section (defaults where absent); unknown sections rejected."""
    sections = _sections()
    unknown = sorted(set(settings) - set(sections))
    if unknown:
        raise ConfigError(f"unknown settings section(s) {', '.join(map(repr, unknown))}; "
                          f"allowed: {', '.join(sections)}")
    cfg = {name: cls.from_dict(dict(settings.get(name, {}))) for name, cls in sections.items()}
    _check_across(cfg)
    return cfg


def refuse_unread(where: str, given: Mapping[str, Any], unread: Mapping[str, str],
                  source: str = "--config / --set") -> None:
    """Refuse settings that a run does not use: its record would show values that did not run.

    ``given`` holds the settings as ``source`` gave them ({section: {field: value}}, before defaults);
    ``unread`` maps "section" or "section.field" to what the run uses instead (the message's end).
    """
    for key, instead in unread.items():
        section, _, field = key.partition(".")
        fields = given.get(section, {})
        fields = fields if isinstance(fields, Mapping) else {}
        if (field in fields) if field else bool(fields):
            what = key if field else f"[{section}]"
            raise ConfigError(f"{where}: {source} sets {what}, which is not used: {instead}")


def _check_across(cfg: Mapping[str, Config]) -> None:
    """The constraints between sections, which no section can check alone: the L1-DRAC period and the rigid
    body's physics step against the control step (otherwise refused only by the first rollout that uses them,
    after demonstrations and training)."""
    dt = cfg["timing"].dt
    periods_ratio("the control step timing.dt", dt, "l1.T_s", cfg["l1"].T_s)
    periods_ratio("the physics step mujoco.timestep", cfg["mujoco"].timestep, "the control step timing.dt", dt)


def merge(*layers: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Later layers override earlier ones field by field (a nested config's table, e.g. reproduce.rho, too)."""
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for section, fields in layer.items():
            if not isinstance(fields, Mapping):
                raise ConfigError(f"settings section {section!r} must be a table of fields")
            _merge_into(out.setdefault(section, {}), fields)
    return out


def _merge_into(into: dict[str, Any], fields: Mapping[str, Any]) -> None:
    for key, value in fields.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), Mapping):
            into[key] = dict(into[key])
            _merge_into(into[key], value)
        else:
            into[key] = value
