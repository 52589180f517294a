"""The learning layer (paper, Sections II-B and III): one module per concept.

| module          | concept                                                                |
|-----------------|------------------------------------------------------------------------|
| ``expert_data`` | the demonstrations as torch tensors, checked for the order p            |
| ``tasil``       | TaSIL of order p (eq. 3); p = 0 is BC                                   |
| ``dr_tasil``    | distributionally robust TaSIL (eq. 10): the W2 adversary and its dual   |
| ``safety``      | Wasserstein-CVaR tightened constraints and the safe loss (eqs. 14-15)   |
| ``rho``         | rho_a of Proposition 1 by Monte Carlo (W2 distance convention)          |
| ``methods``     | the method names, and which take the robust loss (no torch import)      |
| ``train``       | ``TrainConfig`` and ``train``: bc, tasil, dr-tasil, drs-tasil            |
| ``checkpoint``  | ``load_policy(run_dir)``                                                |
"""
