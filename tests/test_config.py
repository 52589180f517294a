"""Bad input is rejected at construction with the field's name and the allowed values."""

import math

import pytest

from drsil_mj.config import ConfigError
from drsil_mj.demos import DemoConfig
from drsil_mj.initial_conditions import InitialConditionConfig
from drsil_mj.planner.expert import ExpertConfig
from drsil_mj.plant.uav import UAVConfig
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig


@pytest.mark.parametrize(
    "build, fragments",
    [
        (lambda: TimingConfig(dt=0.03), ["planner_period", "multiple of", "dt"]),
        (lambda: TimingConfig(horizon=15.05), ["horizon", "multiple of", "planner_period"]),
        (lambda: TimingConfig(dt=0.0), ["dt", "> 0"]),
        (lambda: DemoConfig(n_rollouts=0), ["n_rollouts", ">= 1"]),
        (lambda: DemoConfig(steps=-3), ["steps", ">= 1"]),
        (lambda: DemoConfig(seed=-1), ["DemoConfig.seed", ">= 0"]),
        (lambda: UncertaintyConfig(n_sinusoids=0), ["n_sinusoids", ">= 1"]),
        (lambda: UAVConfig(psi_0=math.inf), ["psi_0", "finite"]),
        (lambda: UAVConfig(J_x=math.nan), ["J_x", "finite"]),
        (lambda: UAVConfig(J_z=-0.02), ["J_z", "> 0"]),
        (lambda: UAVConfig(R=(1.0, 0.1, 0.1)), ["R", "4 entries"]),
        (lambda: UAVConfig(R=(1.0, 0.0, 0.1, 0.1)), ["R[1]", "> 0"]),
        # No weight on p_y (or all weights zero): no LQR gain stabilizes the UAV (python-control failed with an
        # error naming no field, or, for Q = 0, returned K = 0 and a B_c without rank).
        (lambda: UAVConfig(Q=(10.0, 0.0, 100.0) + (0.0,) * 5 + (10.0,) + (0.0,) * 3), ["Q[1]", "p_y", "> 0"]),
        (lambda: UAVConfig(Q=(0.0,) * 12), ["Q[0]", "p_x", "> 0"]),
        (lambda: UAVConfig(Q=(1.0,) * 8 + (0.0,) + (1.0,) * 3), ["Q[8]", "psi", "> 0"]),
        (lambda: ExpertConfig(radial_gain=1.5), ["radial_gain", "(0.0, 1.0]"]),
        (lambda: TaskConfig(safe_halfplanes=((0.0, 0.0, 1.0),)), ["safe_halfplanes[0]", "non-zero"]),
        (lambda: InitialConditionConfig(angle_range=(1.0, 0.5)), ["angle_range", "low < high"]),
        (lambda: UncertaintyConfig(amplitude_ranges=((0.1, 0.0),) * 4), ["amplitude_ranges[0]", "low <= high"]),
    ],
)
def test_bad_values_name_the_field_and_range(build, fragments):
    with pytest.raises(ConfigError) as e:
        build()
    for f in fragments:
        assert f in str(e.value), (f, str(e.value))


def test_unknown_option_lists_the_allowed_ones():
    with pytest.raises(ConfigError) as e:
        UAVConfig.from_dict({"mass": 1.0, "masss": 2.0})
    msg = str(e.value)
    assert "'masss'" in msg and "allowed" in msg and "psi_0" in msg


def test_from_dict_round_trip():
    cfg = UncertaintyConfig(n_sinusoids=3, amplitude_scale=2.0)
    assert UncertaintyConfig.from_dict(cfg.to_dict()) == cfg
    d = DemoConfig(n_rollouts=3, initial=InitialConditionConfig(radial_halfwidth=0.05))
    assert DemoConfig.from_dict(d.to_dict()) == d


def test_configs_are_frozen():
    cfg = UAVConfig()
    with pytest.raises(Exception):
        cfg.mass = 2.0  # type: ignore[misc]


def _all_configs():
    """Every Config subclass in the package (each module imported, the CLI entry point excepted)."""
    import importlib
    import pkgutil

    import drsil_mj
    from drsil_mj.config import Config

    for m in pkgutil.walk_packages(drsil_mj.__path__, "drsil_mj."):
        if not m.name.endswith("__main__"):
            importlib.import_module(m.name)

    def below(c):
        for s in c.__subclasses__():
            yield s
            yield from below(s)

    return sorted(set(below(Config)), key=lambda c: f"{c.__module__}.{c.__name__}")


def _documented_fields(cls) -> set[str]:
    """The fields with a string literal right below them in the class body."""
    import ast
    import inspect
    import textwrap

    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {st.target.id for st, nxt in zip(body, body[1:] + [None])
            if isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name)
            and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)}


def test_every_config_field_is_documented_and_refuses_a_wrong_type():
    """The guide's contract for every config, checked on all of them: one docstring per field, and a value of the
    wrong kind (NaN for a number, a fraction for a count, 1 for a flag, a number where a list belongs) is a
    ConfigError naming the field, not a TypeError from inside ``__post_init__`` or a silently accepted value."""
    import dataclasses
    import typing

    from drsil_mj.config import Config

    configs = _all_configs()
    assert len(configs) >= 15, [c.__name__ for c in configs]
    wrong = {float: [math.nan, math.inf, "1", True], int: [0.5, "1", True], bool: [1, "true", None],
             str: [3, None], tuple: [3, None, "ab"]}
    problems = []
    for cls in configs:
        missing = set(cls.field_names()) - _documented_fields(cls)
        problems += [f"{cls.__name__}.{name}: no docstring" for name in sorted(missing)]
        base = {name: getattr(cls(), name) for name in cls.field_names()}
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if not f.init:
                continue
            tp = hints[f.name]
            key = tuple if typing.get_origin(tp) is tuple else tp
            values = wrong.get(key, [object()]) if not (isinstance(tp, type) and issubclass(tp, Config)) else [3]
            for v in values:
                try:
                    cls(**{**base, f.name: v})
                    problems.append(f"{cls.__name__}.{f.name} accepts {v!r}")
                except ConfigError as e:
                    if f.name not in str(e):
                        problems.append(f"{cls.__name__}.{f.name}: {v!r} refused without naming it: {e}")
                except Exception as e:  # noqa: BLE001 - any other exception is what this test catches
                    problems.append(f"{cls.__name__}.{f.name}: {v!r} -> {type(e).__name__}: {e}")
    assert not problems, "\n".join(problems)


def test_periods_divide_exactly_up_to_rounding_only():
    """0.1 / 0.01 is not exactly 10 in binary but counts as 10; a ratio 1e-4 off an integer is refused, and so is a
    planner period so far below dt that the ratio rounds to 0 within the rounding tolerance."""
    assert TimingConfig(dt=0.01, planner_period=0.1, horizon=15.0).control_steps == 1500
    with pytest.raises(ConfigError, match="planner_period = 0.10001 must be a positive integer multiple of"):
        TimingConfig(dt=0.01, planner_period=0.10001, horizon=0.10001)
    with pytest.raises(ConfigError, match="planner_period = 1e-12 must be a positive integer multiple of"):
        TimingConfig(dt=1.0, planner_period=1e-12, horizon=1e-12)


def test_an_integer_for_a_real_field_becomes_a_float():
    """mass = 2 (a TOML or JSON integer) and mass = 2.0 give the same config and the same to_dict, so the JSON that
    keys a stage's cache does not depend on how a number was written."""
    import json

    a, b = UAVConfig.from_dict({"mass": 2}), UAVConfig.from_dict({"mass": 2.0})
    assert type(a.mass) is float
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())


def test_replace_refuses_an_unknown_field_by_name():
    with pytest.raises(ConfigError, match=r"TaskConfig: unknown option\(s\) 'radus'; allowed: radius"):
        TaskConfig().replace(radus=1.0)
    assert TaskConfig().replace(radius=1.0).radius == 1.0


def test_a_numpy_array_is_a_sequence_and_numpy_scalars_serialize():
    """Configs built from numpy values (Q as an array, counts as np.int64) store plain tuples and give JSON-ready
    to_dict output."""
    import json

    import numpy as np

    cfg = UAVConfig(Q=np.array(UAVConfig().Q))
    assert cfg.Q == UAVConfig().Q and type(cfg.Q) is tuple
    d = DemoConfig(n_rollouts=np.int64(3), seed=np.int64(1))
    assert json.loads(json.dumps(d.to_dict()))["n_rollouts"] == 3


def test_a_list_of_the_wrong_length_is_refused_not_truncated():
    """from_dict keeps the entries beyond a fixed-length tuple's, so the config's own check refuses them."""
    with pytest.raises(ConfigError, match=r"TaskConfig.center must be \(x, y\)"):
        TaskConfig.from_dict({"center": [0.0, 0.0, 1.0]})
    with pytest.raises(ConfigError, match="InitialConditionConfig.angle_range must be"):
        InitialConditionConfig.from_dict({"angle_range": [0.0, 1.0, 2.0]})


def test_a_nested_config_given_a_value_says_it_is_a_table_of_fields():
    """`--set reproduce.rho=5` (or `train.policy = 3` in a file): the message names the nested config's fields
    and how to set one, not only the class the value should have been."""
    from drsil_mj.reproduce import ReproduceConfig

    with pytest.raises(ConfigError, match=r"ReproduceConfig\.rho is a table of RhoConfig fields \(n_samples, "
                                          r".*got 5; set one field with one more dot \(e\.g\. --set SECTION\.rho\."
                                          r"n_samples=VALUE\)"):
        ReproduceConfig.from_dict({"rho": 5})
    assert ReproduceConfig.from_dict({"rho": {"n_samples": 7}}).rho.n_samples == 7


def test_an_optional_field_given_the_string_none_is_told_to_write_null():
    """`--set train.rho_a=none` reached the field as the string 'none' and was refused as "not a finite real
    number", without a word about the allowed unset value; null (or a number) is taken."""
    from drsil_mj.learning.train import TrainConfig

    for word in ("none", "None", "NULL"):
        with pytest.raises(ConfigError, match=rf"TrainConfig\.rho_a may be unset, written null .*string '{word}'"):
            TrainConfig.from_dict({"rho_a": word})
    assert TrainConfig.from_dict({"rho_a": None}).rho_a is None
    assert TrainConfig.from_dict({"rho_a": 0.02}).rho_a == 0.02
