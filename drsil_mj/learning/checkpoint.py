"""Loading a trained policy from its run directory (written by :func:`drsil_mj.learning.train.train`).

A run directory holds ``policy.pt``, the policy's ``state_dict`` (tensors only), and
``config.json``, the run's configuration, whose ``train.policy`` table rebuilds the
architecture. The weights are read with ``torch.load(..., weights_only=True)``: no
pickled object is ever executed. A missing file, a corrupted or truncated checkpoint,
or weights that do not fit the recorded architecture are clear errors.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import torch

from ..config import ConfigError
from ..planner.policy import MLPPolicy, PolicyConfig

__all__ = ["load_policy", "load_run_config"]


def load_run_config(run_dir: "str | os.PathLike[str]") -> dict:
    """The run's ``config.json`` as a dict."""
    run = Path(run_dir)
    if not run.is_dir():
        raise FileNotFoundError(f"no training run directory at {run}")
    path = run / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run} is not a training run: it lacks config.json")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is corrupted (not valid JSON): {e}") from e
    if not isinstance(meta, dict) or not isinstance(meta.get("train"), dict) \
            or not isinstance(meta["train"].get("policy"), dict):
        raise ValueError(f"{path} lacks the train.policy table that describes the network")
    return meta


def load_policy(run_dir: "str | os.PathLike[str]", device: "str | torch.device" = "cpu") -> MLPPolicy:
    """The trained policy of ``run_dir`` (eval mode, on ``device``)."""
    run = Path(run_dir)
    meta = load_run_config(run)
    try:
        config = PolicyConfig.from_dict(meta["train"]["policy"])
    except ConfigError as e:
        raise ValueError(f"{run / 'config.json'} has an invalid policy configuration: {e}") from e
    weights = run / "policy.pt"
    if not weights.is_file():
        raise FileNotFoundError(f"{run} lacks the checkpoint policy.pt")
    if not zipfile.is_zipfile(weights):  # torch.save writes a zip archive
        raise ValueError(f"{weights} is not a readable policy checkpoint (not a torch zip archive: corrupted or "
                         "another file)")
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, wrong magic number, disallowed pickle global, ...
        raise ValueError(f"{weights} is not a readable policy checkpoint (corrupted or not a state_dict): {e}") from e
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{weights} does not hold a state_dict of tensors")
    policy = MLPPolicy(config)
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{weights} does not fit the architecture recorded in config.json: {e}") from e
    own = policy.state_dict()  # load_state_dict casts: a float64 checkpoint would fly as float32, unsaid
    cast = sorted(f"{k} ({str(v.dtype).removeprefix('torch.')})" for k, v in state.items() if v.dtype != own[k].dtype)
    if cast:
        raise ValueError(f"{weights} holds tensors of another dtype than config.json's train.policy.dtype = "
                         f"{config.dtype!r}: {', '.join(cast)}")
    bad = sorted(k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all())
    if "input_std" in state and not (state["input_std"] > 0).all():
        bad.append("input_std (not > 0)")
    if bad:  # training stops on a non-finite loss, so such a file is damaged or hand-made
        raise ValueError(f"{weights} holds non-finite or invalid tensors: {', '.join(bad)}")
    return policy.to(device).eval()
