"""Benchmark suites: small declarative TOML files under ``benchmarks/``, run by ``drsil-mj bench``.

A suite names the policies (training methods), the operating conditions, the plants, the
number of rollouts, the training seeds and an optional sweep; every point of the sweep is
trained (per method and training seed) and evaluated (per condition and plant), with the
results written in reproduce's format (summary.json with extra keys per row, summary.csv,
figures). Everything is validated before anything runs.

    name = "uncertainty_sweep"                 # required; letters, digits, _ - . (names the figure file)
    description = "..."
    plants = ["linear", "mujoco"]              # default: both
    n = 100                                    # evaluation rollouts per point (> 0)
    eval_seed = 0                              # seed of the evaluation initial conditions / noise
    training_seeds = [0, 1, 2]                 # one trained policy per method and seed (default 3)
    policies = ["tasil", "drs-tasil"]          # methods: bc, tasil, dr-tasil, drs-tasil
    conditions = ["uncertain_l1"]              # nominal, uncertain, uncertain_l1 (and nominal_NAME,
                                               # uncertain_NAME for each of [augmentations])
    cases = ["tasil_nominal", ...]             # or the paper's cases (each a method and a condition)
    calibrate = true                           # rho by Monte Carlo under each seed's TaSIL policy (train.rho
                                               # then set nowhere; false: the settings' or sweep's train.rho)
    [sweep]                                    # section.field = [values]; several give their grid
    "uncertainty.amplitude_scale" = [0.5, 1.0, 1.5, 2.0]
    [figure]
    x = "uncertainty.amplitude_scale"          # the swept parameter on the x axis
    metrics = ["violation_rate", "imitation_gap_mean"]
    kind = "lines"                             # "lines" (metric vs x) or "tradeoff" (metric[0] vs metric[1])
    [settings]                                 # overrides of any settings section for the whole suite
    train = { iterations = 1000 }
    [augmentations]                            # your controllers in L1-DRAC's slot: NAME = "FILE.py:NAME"
    observer = "mine.py:DisturbanceObserver"   # (relative to the suite file) or "MODULE:NAME" (from the suite
                                               # file's folder, then the current directory); each one adds the
                                               # conditions nominal_observer and uncertain_observer

A controller's evaluations are cached under its name and the sha256 of its source file as loaded (an edit runs
them again, a moved suite reuses them; a file that it imports is not part of the key).

Lists hold distinct entries (a repeated seed or sweep value would count twice in the means over seeds),
and what the suite sets itself is set by no sweep, settings or ``--set``: ``train.method`` (each row's
policy or case), ``demos.seed`` (each training seed), ``train.rho`` when it calibrates, and ``[reproduce]``.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import re
import sysconfig
import time
import tomllib
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

from .config import ConfigError
from .evaluation.cases import CASES_BY_NAME, PAPER_CASES, PLANTS, Case
from .evaluation.metrics import METRIC_KEYS
from .evaluation.summary import markdown_table, summary_csv, validate_summary
from .io import write_json, write_text
from .learning.methods import METHODS, ROBUST_METHODS
from .stages import StageCache, provenance, write_directory

__all__ = ["CONDITIONS", "METHODS", "Suite", "check_overrides", "load_suite", "run_suite", "suites_dir", "SUITES_DIR"]

#: Operating conditions: (uncertain, l1).
CONDITIONS = {"nominal": (False, False), "uncertain": (True, False), "uncertain_l1": (True, True)}


def suites_dir(source: Optional[Path] = None, installed: Optional[Path] = None) -> Path:
    """The shipped suites: ``benchmarks/`` of the source tree (a checkout, ``pip install -e .``), else the
    copies that a regular install puts under ``<prefix>/share/drsil-mj/benchmarks/`` (pyproject's data-files)."""
    source = source or Path(__file__).resolve().parent.parent / "benchmarks"
    installed = installed or Path(sysconfig.get_path("data")) / "share" / "drsil-mj" / "benchmarks"
    return source if (source / "paper.toml").is_file() or not installed.is_dir() else installed


SUITES_DIR = suites_dir()
_TOP_KEYS = ("name", "description", "plants", "n", "eval_seed", "training_seeds", "policies", "conditions", "cases",
             "calibrate", "sweep", "figure", "settings", "augmentations")
_FIGURE_KEYS = ("x", "metrics", "kind")
_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")


@dataclasses.dataclass(frozen=True)
class Suite:
    """A validated suite."""

    name: str
    description: str
    plants: tuple[str, ...]
    n: int
    eval_seed: int
    training_seeds: tuple[int, ...]
    runs: tuple[Case, ...]
    calibrate: bool
    sweep: dict[str, list[Any]]
    figure: dict[str, Any]
    settings: dict[str, dict[str, Any]]
    path: Optional[Path] = None

    def points(self) -> list[dict[str, Any]]:
        """Every point of the sweep grid as {section.field: value} (one empty point without a sweep)."""
        keys = list(self.sweep)
        return [dict(zip(keys, combo)) for combo in itertools.product(*(self.sweep[k] for k in keys))] or [{}]

    def settings_at(self, point: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        """The suite's settings with a sweep point applied."""
        out = {k: dict(v) for k, v in self.settings.items()}
        for key, value in point.items():
            section, field = key.split(".", 1)
            out.setdefault(section, {})[field] = value
        return out


def _err(where: str, msg: str) -> ConfigError:
    return ConfigError(f"suite {where}: {msg}")


def _positive_int(where: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise _err(where, f"must be a positive integer, got {v!r}")
    return v


def _seed(where: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise _err(where, f"must be a non-negative integer, got {v!r}")
    return v


def _names(where: str, v: Any, what: str, allowed: Any) -> tuple[str, ...]:
    """A non-empty list of distinct names, each one of ``allowed`` (``what``: e.g. "policy", for the messages)."""
    allowed = tuple(allowed)
    if not isinstance(v, list) or not v:
        raise _err(where, f"must be a non-empty list of {what} names (e.g. [{allowed[0]!r}]), got {v!r}; "
                          f"allowed: {', '.join(allowed)}")
    for x in v:
        if x not in allowed:
            raise _err(where, f"unknown {what} {x!r}; allowed: {', '.join(allowed)}")
    _distinct(where, v, "names")
    return tuple(v)


def _distinct(where: str, v: Any, verb: str = "lists") -> None:
    """Refuse repeated entries: a repeated seed or sweep value would be trained twice and weigh twice in the means."""
    repeated = [x for i, x in enumerate(v) if x in v[:i]]
    if repeated:
        raise _err(where, f"{verb} {', '.join(map(repr, dict.fromkeys(repeated)))} more than once")


def _check_unused(where: str, calibrates: bool, sources: list[tuple[str, Mapping[str, Any]]]) -> None:
    """Settings that a suite sets itself may not come from the sweep, the settings or the overrides (the rows
    would be labelled with values that did not run): the method, the demonstrations' seed, a calibrated rho
    and reproduce's own section."""
    from .presentation.settings import refuse_unread

    unused = {"train.method": "the methods are the suite's 'policies' (or 'cases')",
              "demos.seed": "the demonstrations of each training seed are drawn with that seed ('training_seeds')",
              "reproduce": "bench runs the suite's n rollouts with its seeds and sizes its calibration with [rho]; "
                           "[reproduce] is for drsil-mj reproduce"}
    if calibrates:
        unused["train.rho"] = ("calibrate = true computes it by Monte Carlo for the robust methods; set "
                               "calibrate = false to give rho yourself")
    for label, sections in sources:
        refuse_unread(f"suite {where}", sections if isinstance(sections, Mapping) else {}, unused, source=label)


def resolve_suite_path(spec: "str | os.PathLike[str]") -> Path:
    """A suite name (``benchmarks/<name>.toml``) or a path to a TOML file.

    A directory of the same name (``results/paper/``, what ``reproduce`` writes, seen from ``results/``) does not
    hide the shipped suite: only a file is taken as a path."""
    p = Path(spec)
    if p.suffix == ".toml" or p.is_file():
        if not p.is_file():
            raise ConfigError(f"suite file {p} is a directory, not a file" if p.is_dir()
                              else f"suite file {p} does not exist")
        return p
    cand = SUITES_DIR / f"{spec}.toml"
    if not cand.is_file():
        known = sorted(f.stem for f in SUITES_DIR.glob("*.toml"))
        there = f" ({p} is a directory, not a suite file)" if p.is_dir() else ""
        raise ConfigError(f"unknown suite {str(spec)!r}{there}; known: {', '.join(known)} (or give a .toml path)")
    return cand


def load_suite(spec: "str | os.PathLike[str]") -> Suite:
    """Parse and validate a suite file (every setting of every sweep point is built once)."""
    from .presentation.settings import build

    path = resolve_suite_path(spec)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"suite file {path} does not parse: {e}") from e
    where = str(path)
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise _err(where, f"unknown key(s) {', '.join(map(repr, unknown))}; allowed: {', '.join(_TOP_KEYS)}")
    if not isinstance(data.get("name"), str) or not data["name"]:
        raise _err(where, "needs a 'name' (a non-empty string)")
    if not _NAME.fullmatch(data["name"]):  # it names the suite's figure file inside --out
        raise _err(f"{where}: name", f"must be letters, digits, '_', '-' and '.' (not first), got {data['name']!r}")
    plants = _names(f"{where}: plants", data.get("plants", list(PLANTS)), "plant", PLANTS)
    n = _positive_int(f"{where}: n", data.get("n", 100))
    eval_seed = _seed(f"{where}: eval_seed", data.get("eval_seed", 0))
    seeds = data.get("training_seeds", [0, 1, 2])
    if not isinstance(seeds, list) or not seeds:
        raise _err(f"{where}: training_seeds", f"must be a non-empty list of seeds, got {seeds!r}")
    seeds = tuple(_seed(f"{where}: training_seeds", s) for s in seeds)
    _distinct(f"{where}: training_seeds", seeds)
    runs: list[Case] = []
    augmentations = _augmentations(where, data.get("augmentations", {}), path.parent)
    if "cases" in data:
        if "policies" in data or "conditions" in data:
            raise _err(where, "give either 'cases' or 'policies' + 'conditions', not both")
        if augmentations:
            raise _err(where, "[augmentations] are run as conditions: give 'policies' + 'conditions', not 'cases'")
        runs = [CASES_BY_NAME[c] for c in _names(f"{where}: cases", data["cases"], "case", CASES_BY_NAME)]
    else:
        if "policies" not in data:
            raise _err(where, f"needs 'policies' (a non-empty list of {', '.join(METHODS)}) or 'cases'")
        policies = _names(f"{where}: policies", data["policies"], "policy", METHODS)
        conditions = {name: (uncertain, l1, None, None) for name, (uncertain, l1) in CONDITIONS.items()}
        for aug, spec in augmentations.items():
            conditions[f"nominal_{aug}"] = (False, False, spec, aug)
            conditions[f"uncertain_{aug}"] = (True, False, spec, aug)
        chosen = _names(f"{where}: conditions", data.get("conditions", ["uncertain_l1"]), "condition", conditions)
        unused = [aug for aug in augmentations if all(conditions[c][3] != aug for c in chosen)]
        if unused:
            raise _err(f"{where}: augmentations", f"{', '.join(map(repr, unused))} run in no condition: add "
                       f"{' or '.join(f'uncertain_{a}' for a in unused)} to 'conditions', or leave it out")
        runs = [Case(f"{m}_{c}", m, *conditions[c][:2], augmentation=conditions[c][2]) for m in policies
                for c in chosen]
    calibrate = data.get("calibrate", True)
    if not isinstance(calibrate, bool):
        raise _err(f"{where}: calibrate", f"must be true or false, got {calibrate!r}")
    sweep = data.get("sweep", {})
    if not isinstance(sweep, dict):
        raise _err(f"{where}: sweep", "must be a table of section.field = [values]")
    for key, values in sweep.items():
        if key.count(".") != 1:
            raise _err(f"{where}: sweep", f"parameter {key!r} must be 'section.field'")
        if not isinstance(values, list) or not values:
            raise _err(f"{where}: sweep.{key}", f"must be a non-empty list of values, got {values!r}")
        _distinct(f"{where}: sweep.{key}", values)
    figure = data.get("figure", {})
    if not isinstance(figure, dict):
        raise _err(f"{where}: figure", f"must be a table (x, metrics, kind), got {figure!r}")
    figure = dict(figure)
    unknown = sorted(set(figure) - set(_FIGURE_KEYS))
    if unknown:
        raise _err(f"{where}: figure", f"unknown key(s) {', '.join(map(repr, unknown))}; allowed: "
                   f"{', '.join(_FIGURE_KEYS)}")
    figure["metrics"] = list(_names(f"{where}: figure.metrics", figure.get("metrics", ["imitation_gap_mean",
                                                                                       "violation_rate"]),
                                    "metric", METRIC_KEYS))
    if figure.get("kind") == "tradeoff" and len(figure["metrics"]) != 2:
        raise _err(f"{where}: figure.metrics", f"a tradeoff figure plots two metrics, got {figure['metrics']!r}")
    figure.setdefault("kind", "lines")
    if figure["kind"] not in ("lines", "tradeoff"):
        raise _err(f"{where}: figure.kind", f"must be 'lines' or 'tradeoff', got {figure['kind']!r}")
    if "x" in figure and not isinstance(figure["x"], str):
        raise _err(f"{where}: figure.x", f"must be the name of one swept parameter (a string), got {figure['x']!r}")
    if sweep:
        figure.setdefault("x", next(iter(sweep)))
        if figure["x"] not in sweep:
            raise _err(f"{where}: figure.x", f"must be one of the swept parameters {', '.join(sweep)}")
    elif "x" in figure:
        raise _err(f"{where}: figure.x", "names the swept parameter on the x axis, but the suite has no [sweep]")
    settings = data.get("settings", {})
    if not isinstance(settings, dict) or not all(isinstance(v, dict) for v in settings.values()):
        raise _err(f"{where}: settings", "must be a table of sections, each a table of fields")
    swept: dict[str, dict[str, Any]] = {}
    for key, values in sweep.items():
        section, field = key.split(".", 1)
        swept.setdefault(section, {})[field] = values
    _check_unused(where, calibrate and any(r.method in ROBUST_METHODS for r in runs),
                  [("[sweep]", swept), ("[settings]", settings)])
    suite = Suite(name=data["name"], description=str(data.get("description", "")), plants=plants, n=n,
                  eval_seed=eval_seed, training_seeds=seeds, runs=tuple(runs), calibrate=calibrate,
                  sweep={k: list(v) for k, v in sweep.items()}, figure=figure, settings=settings, path=path)
    for point in suite.points():  # every configuration of the suite, validated before any work
        try:
            build(suite.settings_at(point))
        except ConfigError as e:
            raise _err(f"{where}: point {point or '(no sweep)'}", str(e)) from e
    return suite


_AUG_NAME = re.compile(r"[a-z][a-z0-9_]*")


def _augmentations(where: str, table: Any, base: Path) -> dict[str, str]:
    """[augmentations]: name -> the factory's spec (a FILE.py resolved against the suite file's folder), each
    imported and checked against the augmentation contract here, before any work."""
    from .control.augmentation import from_spec
    from .user_code import spec_parts

    if not isinstance(table, dict):
        raise _err(f"{where}: augmentations", 'must be a table of NAME = "FILE.py:NAME" or "MODULE:NAME"')
    out = {}
    for name, spec in table.items():
        at = f"{where}: augmentations.{name}"
        if not _AUG_NAME.fullmatch(name) or name.startswith("l1"):
            raise _err(at, "the name must be lower-case letters, digits and '_' (a letter first), and not begin "
                           "with 'l1' (its conditions are nominal_NAME and uncertain_NAME, beside uncertain_l1)")
        parts = spec_parts(spec) if isinstance(spec, str) else None
        if parts is None:
            raise _err(at, f'must be "FILE.py:NAME" or "MODULE:NAME", got {spec!r}')
        if parts[0].endswith(".py"):  # relative to the suite file, recorded absolute
            spec = f"{(base / parts[0]).resolve()}:{parts[1]}"
        from_spec(spec, f"suite {at}", search=base)  # a MODULE:NAME from the suite file's folder, then the cwd
        twice = [other for other, known in out.items() if known == spec]
        if twice:
            raise _err(at, f"names the controller of augmentations.{twice[0]} again ({spec})")
        out[name] = spec
    return out


def check_overrides(suite: Suite, overrides: Mapping[str, Mapping[str, Any]]) -> None:
    """Settings given on top of a suite (``--set``, ``--config``): none of them a swept parameter (it would
    replace every point's value, and mislabel the rows), and valid at every point."""
    from .learning.train import check_rho_coordinates
    from .plant.mujoco import check_backend
    from .presentation.settings import build, merge

    calibrates = suite.calibrate and any(r.method in ROBUST_METHODS for r in suite.runs)
    _check_unused(repr(suite.name), calibrates, [("--set / --config", overrides)])
    swept = sorted(k for k in suite.sweep if k.split(".", 1)[1] in overrides.get(k.split(".", 1)[0], {}))
    if swept:
        raise ConfigError(f"the settings given on top of suite {suite.name!r} set {', '.join(swept)}, which the suite "
                          f"sweeps ({'; '.join(f'{k} = {suite.sweep[k]}' for k in swept)}); drop them, or change "
                          "the suite's [sweep]")
    for point in suite.points():
        try:
            cfg = build(merge(suite.settings_at(point), overrides))
            if calibrates:  # the calibrated rho is added to train's rho_a (run_suite)
                check_rho_coordinates("rho.coordinates", cfg["rho"].coordinates, cfg["train"].rho_a_components)
            if "mujoco" in suite.plants:
                check_backend(cfg["mujoco"])
        except ConfigError as e:
            raise ConfigError(f"suite {suite.name!r}, point {point or '(no sweep)'}: {e}") from e


def run_suite(
    suite: Suite,
    *,
    out: "str | os.PathLike[str]",
    cache: "str | os.PathLike[str] | None" = None,
    overrides: Optional[Mapping[str, Mapping[str, Any]]] = None,
    log: Callable[[str], None] = print,
    command: Optional[str] = None,
) -> dict[str, Any]:
    """Train, calibrate and evaluate every point; write summary.json/csv/md, provenance.json and the figures
    to ``out``."""
    from .learning.checkpoint import load_run_config
    from .pipeline import Experiment
    from .presentation.settings import build, merge
    from .user_code import spec_parts

    overrides = {k: dict(v) for k, v in (overrides or {}).items()}
    check_overrides(suite, overrides)
    out, stages = StageCache.for_results(out, cache, "bench", log)
    with stages.locked():  # one run at a time on this cache (and --out)
        rows: list[dict[str, Any]] = []
        t0 = time.perf_counter()
        first_evals: dict[str, dict[str, Any]] = {}
        robust = any(r.method in ROBUST_METHODS for r in suite.runs)
        paper_names = {(c.method, c.uncertain, c.l1): c.name for c in PAPER_CASES}
        points = suite.points()
        first_point = points[0]
        for point in points:
            exp = Experiment(build(merge(suite.settings_at(point), overrides)), stages, log=log)
            for seed in suite.training_seeds:
                demos = exp.demos(seed)
                rho_changes: dict[str, Any] = {}
                if suite.calibrate and robust:  # (train.rho is then set nowhere: load_suite, check_overrides)
                    tasil, d_tasil = exp.train(exp.cfg["train"].replace(method="tasil"), demos, seed)
                    rho_changes = {"rho": float(exp.calibrate(tasil, d_tasil, demos, seed)["rho"])}
                for run in suite.runs:
                    changes = rho_changes if run.method in ROBUST_METHODS else {}
                    policy, d_run = exp.train(exp.cfg["train"].replace(method=run.method, **changes), demos, seed)
                    rho_L = load_run_config(d_run).get("rho", {}).get("rho_L")
                    for plant in suite.plants:
                        ev = exp.evaluate(policy, d_run, run, plant=plant, n=suite.n, seed=suite.eval_seed)
                        if seed == suite.training_seeds[0] and point == first_point:
                            # under its paper name where the run is a paper case (the Fig. 1 panels)
                            key = run.name if run.augmentation else paper_names.get(
                                (run.method, run.uncertain, run.l1), run.name)
                            first_evals.setdefault(plant, {})[key] = ev
                        # the condition in its own keys too (a CSV filters on them without parsing case names); the
                        # controller by its NAME, as the pipeline keys its stages (its spec is in config.augmentations)
                        aug = spec_parts(run.augmentation)[1] if run.augmentation else None
                        rows.append({"plant": plant, "case": run.name, "method": run.method, "uncertain": run.uncertain,
                                     "l1": run.l1, "augmentation": aug, "seed": seed, "rho_L": rho_L, **point,
                                     "metrics": ev.metrics})
        summary = {"cases": rows, "config": {"suite": suite.name, "description": suite.description,
                                             "file": str(suite.path), "n": suite.n, "eval_seed": suite.eval_seed,
                                             "training_seeds": list(suite.training_seeds), "sweep": suite.sweep,
                                             "settings": suite.settings, "overrides": overrides}}
        if any(r.augmentation for r in suite.runs):  # which controller each case ran, and its source's digest
            from .user_code import spec_digest

            summary["config"]["augmentations"] = {
                r.name: {"spec": r.augmentation, "sha256": spec_digest(r.augmentation, f"case {r.name}")}
                for r in suite.runs if r.augmentation}
        validate_summary(summary)
        columns = ("seed", *suite.sweep)  # which training seed and sweep point each row is
        table = markdown_table(summary, columns=columns)

        def report(tmp: Path) -> None:
            write_json(tmp / "summary.json", summary)
            write_text(tmp / "summary.csv", summary_csv(summary))
            write_text(tmp / "summary.md", table + "\n")
            _suite_figures(tmp, suite, rows, first_evals, build(suite.settings_at(first_point))["task"])
            write_json(tmp / "timings.json", {"wall_s": {**stages.timings, "total": time.perf_counter() - t0}})
            write_json(tmp / "provenance.json", provenance(command))

        write_directory(out, report, log, kind="bench")
        log("\n" + table)
        log(f"wrote {out}")
        return summary


def _suite_figures(tmp: Path, suite: Suite, rows: list[dict[str, Any]], first: dict[str, dict[str, Any]],
                   task: Any) -> None:
    from .presentation.figures import paper_figure, save, seeds_figure, sweep_figure, tradeoff_figure

    metrics = suite.figure["metrics"]
    if suite.sweep:
        x = suite.figure["x"]
        if suite.figure["kind"] == "tradeoff":
            save(tradeoff_figure(rows, metrics[0], metrics[1], group_keys=[k for k in suite.sweep if k != x],
                                 label_key=x, title=suite.name), tmp / f"{suite.name}.png")
        else:
            # One line per method, or per case (method and condition) when the suite has several conditions.
            several = len({(r.uncertain, r.l1, r.augmentation) for r in suite.runs}) > 1
            save(sweep_figure(rows, x, metrics, group_key="case" if several else "method", title=suite.name,
                              group_keys=[k for k in suite.sweep if k != x],
                              logx=all(isinstance(v, (int, float)) and v > 0 for v in suite.sweep[x]) and
                              max(suite.sweep[x]) / min(suite.sweep[x]) >= 10), tmp / f"{suite.name}.png")
    else:
        save(seeds_figure(rows, metrics, title=suite.name), tmp / f"{suite.name}.png")
        for plant, evs in first.items():
            if set(evs) & {"tasil_nominal", "tasil_uncertain", "tasil_l1_uncertain", "drs_tasil_l1_uncertain"}:
                save(paper_figure(evs, task, f"{suite.name}: {plant}, training seed {suite.training_seeds[0]}"),
                     tmp / f"fig1_{plant}.png")
