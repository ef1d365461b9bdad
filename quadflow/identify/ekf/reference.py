"""An independent filter on the same problem (one job: filterpy's ExtendedKalmanFilter as a reference).

:func:`run_filterpy_reference` runs filterpy's EKF with quadflow's transition and Jacobian, Q, R, x0 and P0, for
checking (tests hold :func:`.filter.run_filter` equal to it to 1e-9) and timing (benchmarks/bench_ekf.py,
bench_peer_filterpy.py) the filter against one written by others. filterpy is optional (a test dependency).
"""

from __future__ import annotations

import time

import numpy as np

from ...errors import ConfigError
from .filter import input_matrix
from .problem import EKFProblem


def run_filterpy_reference(pb: EKFProblem) -> tuple[np.ndarray, np.ndarray, float]:
    """filterpy's ExtendedKalmanFilter on the same problem (transition, Jacobian, Q, R, x0, P0), for checking and
    timing :func:`run_filter` against an independent filter. Returns ``(X (N, n), P_last, seconds)``.

    The command-resolution term makes Q depend on the step; filterpy's Q is then set before each predict.
    filterpy is optional (a test dependency): without it this raises ConfigError.
    """
    try:
        from filterpy.kalman import ExtendedKalmanFilter
    except ImportError:
        raise ConfigError("run_filterpy_reference needs filterpy (pip install filterpy)") from None

    N, m = pb.Y.shape
    n = pb.x0.size
    Su = pb.Su if pb.Su is not None else np.zeros((N, 4, 4))

    class _EKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            xn, self.F = pb.transition(self.x[:, 0], u)  # type: ignore[has-type]
            self.x = xn[:, None]

    f = _EKF(dim_x=n, dim_z=m)
    f.x, f.P, f.Q, f.R = pb.x0[:, None].copy(), pb.P0.copy(), np.diag(pb.Qd), np.diag(pb.Rd)
    H = np.zeros((m, n))
    H[np.arange(m), pb.obs] = 1.0
    wrap = pb.wrap

    def resid(a, b):
        r = a - b
        r[wrap] = (r[wrap] + np.pi) % (2 * np.pi) - np.pi
        return r

    def hj(x):
        return H

    def hx(x):
        return H @ x

    X = np.zeros((N, n))
    X[0] = pb.x0
    t0 = time.perf_counter()
    for k in range(1, N):
        if np.any(Su[k - 1] != 0):
            Q = np.diag(pb.Qd)
            x = f.x[:, 0]
            B = input_matrix(pb.model, x[:12], pb.spec.theta(x[12:])) * (2.0 * pb.U[k - 1] * pb.dt)
            Q[:12, :12] += B @ Su[k - 1] @ B.T
            f.Q = Q
        f.predict(u=k - 1)
        f.update(pb.Y[k][:, None], HJacobian=hj, Hx=hx, residual=resid)
        X[k] = f.x[:, 0]
    return X, f.P, time.perf_counter() - t0


__all__ = ["run_filterpy_reference"]
