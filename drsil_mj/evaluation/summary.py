"""summary.json of ``reproduce`` and the benchmark suites: schema, validation, CSV and Markdown.

Schema (DESIGN.md, "CLI"): ``{"cases": [{"plant", "case", "metrics"}], "config": {...}}`` where
``metrics`` holds every key of :data:`~drsil_mj.evaluation.metrics.METRIC_KEYS` as
``{"value": float, "ci95": [low, high]}`` (all three null where no rollout has data for it) plus ``n_rollouts``, ``n_diverged`` and ``seed``
(integers). Extra keys per case (e.g. ``method``, sweep parameters) are allowed. Nothing that
varies between runs of the same command (wall times, dates) goes into it, so the same seed on the
same machine gives an identical file; timings go to a separate file.
"""

from __future__ import annotations

import io
import csv
import math
from typing import Any, Mapping

from .metrics import METRIC_KEYS

__all__ = ["SUMMARY_SCHEMA", "validate_summary", "summary_csv", "markdown_table"]


def _interval(kind: str) -> dict[str, Any]:
    return {"type": "object", "required": ["value", "ci95"], "additionalProperties": False,
            "properties": {"value": {"type": kind},
                           "ci95": {"type": "array", "items": {"type": kind}, "minItems": 2, "maxItems": 2}}}


# Numbers, or all three null where no rollout has data (low <= high is validate_summary's: JSON Schema
# cannot compare two values).
_METRIC = {"oneOf": [_interval("number"), _interval("null")]}
SUMMARY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["cases", "config"],
    "properties": {
        "cases": {"type": "array", "minItems": 1, "items": {
            "type": "object", "required": ["plant", "case", "metrics"],
            "properties": {
                "plant": {"enum": ["linear", "mujoco"]},
                "case": {"type": "string"},
                "metrics": {"type": "object",
                            "required": [*METRIC_KEYS, "n_rollouts", "n_diverged", "seed"],
                            "properties": {**{k: _METRIC for k in METRIC_KEYS},
                                           "n_rollouts": {"type": "integer"}, "n_diverged": {"type": "integer"},
                                           "seed": {"type": "integer"}}},
            }}},
        "config": {"type": "object"},
    },
}


def _fail(path: str, msg: str) -> None:
    raise ValueError(f"summary.json: {path}: {msg}")


def validate_summary(d: Any) -> None:
    """Raise ValueError (naming the offending path) unless ``d`` follows SUMMARY_SCHEMA."""
    if not isinstance(d, Mapping):
        _fail("$", "must be an object")
    for key in ("cases", "config"):
        if key not in d:
            _fail("$", f"missing key {key!r}")
    if not isinstance(d["config"], Mapping):
        _fail("$.config", "must be an object")
    if not isinstance(d["cases"], list) or not d["cases"]:
        _fail("$.cases", "must be a non-empty array")
    for i, c in enumerate(d["cases"]):
        where = f"$.cases[{i}]"
        if not isinstance(c, Mapping):
            _fail(where, "must be an object")
        for key in ("plant", "case", "metrics"):
            if key not in c:
                _fail(where, f"missing key {key!r}")
        if c["plant"] not in ("linear", "mujoco"):
            _fail(f"{where}.plant", f"must be 'linear' or 'mujoco', got {c['plant']!r}")
        if not isinstance(c["case"], str):
            _fail(f"{where}.case", "must be a string")
        m = c["metrics"]
        if not isinstance(m, Mapping):
            _fail(f"{where}.metrics", "must be an object")
        for key in METRIC_KEYS:
            if key not in m:
                _fail(f"{where}.metrics", f"missing metric {key!r}")
            v = m[key]
            if not isinstance(v, Mapping) or set(v) != {"value", "ci95"}:
                _fail(f"{where}.metrics.{key}", "must be {'value': number, 'ci95': [low, high]}")
            nums = [v["value"], *v["ci95"]] if isinstance(v["ci95"], list) and len(v["ci95"]) == 2 else None
            if nums == [None, None, None]:
                continue  # no rollout had data for this metric (all diverged before its window)
            if nums is None or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                       for x in nums):
                _fail(f"{where}.metrics.{key}", f"value and ci95 must be finite numbers (or all null), got {v!r}")
            if not v["ci95"][0] <= v["ci95"][1]:
                _fail(f"{where}.metrics.{key}.ci95", f"low > high: {v['ci95']!r}")
        for key in ("n_rollouts", "n_diverged", "seed"):
            if not isinstance(m.get(key), int) or isinstance(m.get(key), bool):
                _fail(f"{where}.metrics.{key}", f"must be an integer, got {m.get(key)!r}")


def summary_csv(d: Mapping[str, Any]) -> str:
    """One row per (plant, case): value, low and high of every metric (an empty cell where it is null)."""
    buf = io.StringIO()
    extra = sorted({k for c in d["cases"] for k in c if k not in ("plant", "case", "metrics")})
    cols = ["plant", "case", *extra]
    for k in METRIC_KEYS:
        cols += [k, f"{k}_ci_low", f"{k}_ci_high"]
    cols += ["n_rollouts", "n_diverged", "eval_seed"]  # the metrics' (evaluation) seed; a suite's "seed" trains
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for c in d["cases"]:
        m = c["metrics"]
        row = [c["plant"], c["case"], *[c.get(k, "") for k in extra]]
        for k in METRIC_KEYS:
            row += ["" if v is None else repr(v) for v in (m[k]["value"], *m[k]["ci95"])]
        row += [m["n_rollouts"], m["n_diverged"], m["seed"]]
        w.writerow(row)
    return buf.getvalue()


def markdown_table(d: Mapping[str, Any],
                   keys: tuple[str, ...] = ("imitation_gap_mean", "violation_rate", "violation_time_fraction",
                                            "max_violation", "tracking_rmse", "tracking_rmse_far",
                                            "diverged_rate"),
                   columns: tuple[str, ...] = ()) -> str:
    """A Markdown table: one row per case entry, value [95 % CI] per metric.

    ``columns``: per-entry keys shown after plant and case (a suite's training seed and swept settings).
    """
    head = "| plant | case | " + "".join(f"{k} | " for k in columns) + " | ".join(keys) + " |"
    rows = [head, "|" + "---|" * (2 + len(columns) + len(keys))]
    for c in d["cases"]:
        m = c["metrics"]
        cells = [f"{c.get(k, '')}" for k in columns]
        cells += [f"{m[k]['value']:.3g} [{m[k]['ci95'][0]:.3g}, {m[k]['ci95'][1]:.3g}]" if m[k]["value"] is not None
                  else "n/a" for k in keys]
        rows.append(f"| {c['plant']} | {c['case']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
