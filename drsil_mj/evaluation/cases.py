"""The four cases of the paper's Fig. 1 (DESIGN.md, "The four cases").

| case                     | policy                                  | uncertainty | L1-DRAC |
|--------------------------|-----------------------------------------|-------------|---------|
| tasil_nominal            | TaSIL (p = 1)                           | no          | no      |
| tasil_uncertain          | TaSIL                                   | yes         | no      |
| tasil_l1_uncertain       | TaSIL                                   | yes         | yes     |
| drs_tasil_l1_uncertain   | distributionally robust and safe TaSIL  | yes         | yes     |

Each runs on both plants, ``linear`` and ``mujoco``, from the same seeded initial conditions.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

__all__ = ["Case", "PAPER_CASES", "CASES_BY_NAME", "PANEL_TITLES", "PLANTS"]

PLANTS = ("linear", "mujoco")


@dataclasses.dataclass(frozen=True)
class Case:
    """One operating condition of a policy."""

    name: str
    """Case key, as in summary.json."""
    method: str
    """Training method of the policy: bc, tasil, dr-tasil, drs-tasil (or "expert")."""
    uncertain: bool
    """True system (epistemic + aleatoric uncertainty) rather than the nominal deterministic one."""
    l1: bool
    """Augment the policy with L1-DRAC."""
    augmentation: Optional[str] = None
    """Or with your own controller in L1-DRAC's slot: its factory's MODULE:NAME or FILE.py:NAME (a suite's
    ``[augmentations]``; drsil_mj.control.augmentation). Not with ``l1``."""


PAPER_CASES = (
    Case("tasil_nominal", "tasil", uncertain=False, l1=False),
    Case("tasil_uncertain", "tasil", uncertain=True, l1=False),
    Case("tasil_l1_uncertain", "tasil", uncertain=True, l1=True),
    Case("drs_tasil_l1_uncertain", "drs-tasil", uncertain=True, l1=True),
)
CASES_BY_NAME = {c.name: c for c in PAPER_CASES}
PANEL_TITLES = {
    "tasil_nominal": "Standard TaSIL, no uncertainty",
    "tasil_uncertain": "Standard TaSIL, with uncertainty",
    "tasil_l1_uncertain": "TaSIL + L1-DRAC, with uncertainty",
    "drs_tasil_l1_uncertain": "DR and safe TaSIL + L1-DRAC, with uncertainty",
}
"""Each case's panel title in the paper's Fig. 1 (its caption, shortened), in the panel order: the figures'
and the video mosaic's captions."""
