"""Source files of a user's own code, written into tmp_path by the tests of the command line and the suites."""

OBSERVER_SOURCE = '''
import numpy as np


class Observer:
    """A disturbance observer in L1-DRAC's slot (README, "Your own controller")."""

    rowwise = True

    def __init__(self, model, n, plant):
        self.A, self.B, self.P, self.n = model.A, model.B, np.linalg.pinv(model.B), n

    def reset(self, x0, mask=None):
        if mask is None:
            self.x, self.u = x0.copy(), np.zeros((self.n, 4))
        else:
            self.x[mask], self.u[mask] = x0[mask], 0.0

    def input(self):
        return self.u

    def update(self, x_next, U_star):
        r = x_next - self.x @ self.A.T - (U_star + self.u) @ self.B.T
        self.u = GAIN_A * self.u - (1 - GAIN_A) * (r @ self.P.T)
        self.x = x_next.copy()


GAIN_A = 0.9
'''
"""A disturbance observer in L1-DRAC's slot (README, "Your own controller"); ``GAIN_A`` is its filter's pole, a
module constant so that a test can edit the file."""
