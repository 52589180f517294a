"""The training methods' names (no torch import: the CLI and the suite loader check them early).

bc is TaSIL of order 0; dr-tasil and drs-tasil take the distributionally robust loss of eq. (10),
drs-tasil adds the safety term of eq. (15).
"""

from __future__ import annotations

__all__ = ["METHODS", "ROBUST_METHODS"]

METHODS = ("bc", "tasil", "dr-tasil", "drs-tasil")
ROBUST_METHODS = ("dr-tasil", "drs-tasil")
"""The methods whose loss is the distributionally robust one (they need rho_L)."""
