"""The closed-loop controllers flown in co-simulation: the cascaded controller and the set-point one.

Frames and units follow :mod:`quadflow.model`: world frame z up (gravity along -z), body Front-Left-Up, ZYX Euler
angles [rad], positions [m], time [s], commands ``u_i`` normalised in [0, 1].

Controller (:class:`Controller`, configured by the frozen :class:`ControllerConfig`), a cascade of

1. **position** PD (+ integral on z) with reference velocity/acceleration feed-forward -> desired acceleration
   (world) -> total thrust along the current body z and desired roll/pitch from the thrust direction and the
   reference yaw, with a tilt limit;
2. **attitude** P on the Euler-angle errors (yaw error wrapped to [-pi, pi)) -> desired Euler rates
   (+ yaw-rate feed-forward) -> desired body rates through ``W(alpha) = M(alpha)^-1``;
3. **rate** P on the body rates -> angular acceleration -> torque ``J a + w x J w`` (+ yaw-acceleration
   feed-forward), using the controller's *own nominal* parameters, never the truth;
4. **mixer**: the inverse of the layout's :meth:`~quadflow.params.RotorLayout.mixer_matrix` scaled by the
   nominal ``b``, ``d``, ``k`` gives ``u_i^2``; yaw is given up first when a rotor would leave [0.1, 0.99]
   (yaw demand is also capped at ``yaw_accel_fraction`` of the yaw authority), then the squares are clipped to
   [0, 1] and ``u_i = sqrt(.)``.

:class:`SetpointController` runs loop 1 alone (plus a yaw angle or yaw-rate set-point) for FMUs that take
thrust and attitude set-points and close their own attitude loop.

Gains are scaled to the vehicle: the attitude bandwidth follows from the control authority (angular
acceleration available around hover, per axis, from the nominal parameters and the layout), the position
bandwidth is a fixed fraction of it. The per-step path (:meth:`Controller.command`) runs on plain Python floats
(no numpy) so the co-simulation master reaches tens of thousands of closed-loop steps per second.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validate import check_number
from ..errors import ConfigError
from ..model import GRAVITY
from ..params import PLUS_PAPER, QuadParams, RotorLayout

__all__ = ["DEFAULT_SETPOINT_POS_BANDWIDTH", "DEFAULT_SETPOINT_YAW_BANDWIDTH", "Controller", "ControllerConfig",
           "SetpointController", "wrap_angle"]


def wrap_angle(a: float) -> float:
    """``a`` [rad] wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of the cascaded controller (immutable).

    Attributes
    ----------
    nominal
        The controller's own guess of the vehicle's parameters; None: use the parameters the vehicle is flown
        with (co-simulation default). It need not equal the truth: the z integrator absorbs a thrust error and
        the loops tolerate tens of percent of inertia error.
    damping
        Damping ratio of every loop.
    att_bandwidth, yaw_bandwidth, pos_bandwidth
        Natural frequencies [rad/s] of the roll/pitch, yaw and position loops; None: scaled to the vehicle
        (see :meth:`Controller.gains`).
    authority_fraction
        Fraction of the angular acceleration available around hover that an error of ``angle_scale`` may ask
        for (sets the scaled attitude bandwidth).
    angle_scale, yaw_scale
        Typical roll/pitch and yaw errors [rad] used by the gain scaling.
    pos_ratio
        Position bandwidth = attitude bandwidth / pos_ratio (time-scale separation), capped at ``pos_max``.
    pos_max
        Cap of the scaled position bandwidth [rad/s].
    z_integral
        Integral gain of the z loop relative to ``pos_bandwidth**3`` (0 disables it).
    max_tilt
        Tilt limit of the desired attitude [rad].
    min_thrust_accel
        Lower limit of the commanded vertical specific force as a fraction of g (never command free fall).
    yaw_accel_fraction
        The yaw loop asks for at most this fraction of the yaw angular acceleration available around hover
        (yaw is the weakest axis; beyond it the yaw reference is followed late rather than driving rotors to 0
        or 1).
    """

    nominal: QuadParams | None = None
    damping: float = 0.8
    att_bandwidth: float | None = None
    yaw_bandwidth: float | None = None
    pos_bandwidth: float | None = None
    authority_fraction: float = 0.6
    angle_scale: float = 0.1
    yaw_scale: float = 0.3
    pos_ratio: float = 4.0
    pos_max: float = 2.0
    z_integral: float = 0.4
    max_tilt: float = math.radians(35.0)
    min_thrust_accel: float = 0.2
    yaw_accel_fraction: float = 0.7

    def __post_init__(self) -> None:
        if self.nominal is not None and not isinstance(self.nominal, QuadParams):
            raise ConfigError("ControllerConfig.nominal must be a QuadParams or None, got "
                              f"{type(self.nominal).__name__}")
        for nm in ("damping", "authority_fraction", "angle_scale", "yaw_scale", "pos_ratio", "pos_max", "max_tilt",
                   "yaw_accel_fraction"):
            check_number(getattr(self, nm), f"ControllerConfig.{nm}", lo=0.0, lo_open=True)
        for nm in ("att_bandwidth", "yaw_bandwidth", "pos_bandwidth"):
            if getattr(self, nm) is not None:
                check_number(getattr(self, nm), f"ControllerConfig.{nm} (None or a number)", lo=0.0, lo_open=True)
        check_number(self.z_integral, "ControllerConfig.z_integral", lo=0.0)
        if not self.max_tilt < math.radians(80.0):
            raise ConfigError(f"ControllerConfig.max_tilt must be below 80 deg (in rad), got {self.max_tilt!r}")
        if not 0 < self.min_thrust_accel < 1:
            raise ConfigError(f"ControllerConfig.min_thrust_accel must be in (0, 1), got {self.min_thrust_accel!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ControllerConfig:
        """From a mapping of field names (an unknown key is an error)."""
        from dataclasses import fields as _fields

        names = [f.name for f in _fields(cls)]
        bad = [k for k in d if k not in names]
        if bad:
            raise ConfigError(f"unknown controller setting(s) {bad}; valid settings are {names}")
        return cls(**dict(d))

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import fields as _fields

        out = {f.name: getattr(self, f.name) for f in _fields(self)}
        out["nominal"] = None if self.nominal is None else self.nominal.as_dict()
        return out


class Controller:
    """The cascaded controller for one vehicle guess, layout and step size (see module docstring).

    Parameters
    ----------
    nominal
        Parameters the controller believes (``config.nominal`` overrides it when set).
    layout
        Rotor layout the commands refer to.
    config
        Immutable settings.
    dt
        Control period [s] (used by the z integrator).

    The configuration and gains are fixed at construction; the only state is the z integrator, cleared by
    :meth:`reset`. :meth:`command` is the per-step path (plain floats).
    """

    def __init__(self, nominal: QuadParams, layout: RotorLayout = PLUS_PAPER,
                 config: ControllerConfig | None = None, dt: float = 0.01) -> None:
        cfg = config if config is not None else ControllerConfig()
        if not isinstance(cfg, ControllerConfig):
            raise ConfigError(f"controller config must be a ControllerConfig, got {type(cfg).__name__}")
        p = cfg.nominal if cfg.nominal is not None else nominal
        if not isinstance(p, QuadParams):
            raise ConfigError(f"controller nominal parameters must be a QuadParams, got {type(p).__name__}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt must be finite and > 0, got {dt!r}")
        self.config = cfg
        self.nominal = p
        self.layout = layout
        self.dt = float(dt)
        A = layout.mixer_matrix()
        if abs(np.linalg.det(A)) < 1e-9:
            raise ConfigError(f"rotor layout {layout.name!r}: mixer matrix is singular; cannot control thrust, "
                              "roll, pitch and yaw independently")
        Ainv = np.linalg.inv(A)
        # u_i^2 = c[i][0] T + c[i][1] tau_x + c[i][2] tau_y + c[i][3] tau_z   (T [N], tau [N m])
        scale = np.array([1.0 / p.b, 1.0 / (p.d * p.b), 1.0 / (p.d * p.b), 1.0 / p.k])
        C = Ainv * scale[None, :]
        self._C = tuple(tuple(float(v) for v in row) for row in C)
        self._gains = self._compute_gains(C)
        g = self._gains
        self._kp_xy = g["pos_bandwidth"] ** 2
        self._kd_xy = 2.0 * cfg.damping * g["pos_bandwidth"]
        self._ki_z = cfg.z_integral * g["pos_bandwidth"] ** 3
        self._k_att = g["att_bandwidth"] / (2.0 * cfg.damping)
        self._k_rate = 2.0 * cfg.damping * g["att_bandwidth"]
        self._k_yaw = g["yaw_bandwidth"] / (2.0 * cfg.damping)
        self._k_yrate = 2.0 * cfg.damping * g["yaw_bandwidth"]
        self._tan_tilt = math.tan(cfg.max_tilt)
        self._a3_max = cfg.yaw_accel_fraction * g["acc_max_yaw"]
        self._iz = 0.0
        self._iz_max = 0.5 * GRAVITY
        self.rate_setpoint: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """Body-rate set-points (FLU) [rad/s] of the last :meth:`command` (the attitude loop's output; what an
        autopilot logs as RATE.RDes/PDes/YDes or vehicle_rates_setpoint)."""

    # ------------------------------------------------------------------ gains
    def _compute_gains(self, C: np.ndarray) -> dict[str, float]:
        p, cfg = self.nominal, self.config
        T_hover = p.m * GRAVITY
        q_hover = C[:, 0] * T_hover
        if np.any(q_hover >= 1.0):
            raise ConfigError(f"vehicle cannot hover: nominal parameters {p.as_dict()} need u^2 = {q_hover.tolist()} "
                              "(> 1) at hover; thrust-to-weight ratio is below 1")
        if np.any(q_hover <= 0.0):
            raise ConfigError(f"rotor layout {self.layout.name!r}: hover needs a non-positive u^2 on some rotor "
                              f"({q_hover.tolist()}); the layout is not a usable quadrotor")
        margin = float(np.min(np.minimum(q_hover, 1.0 - q_hover)))
        # largest torque per axis keeping every rotor inside [0, 1] around hover, as angular acceleration
        J = (p.Jx, p.Jy, p.Jz)
        acc_max = [margin / float(np.max(np.abs(C[:, j + 1]))) / J[j] for j in range(3)]
        wa = math.sqrt(cfg.authority_fraction * min(acc_max[0], acc_max[1]) / cfg.angle_scale)
        wy = math.sqrt(cfg.authority_fraction * acc_max[2] / cfg.yaw_scale)
        wa = cfg.att_bandwidth if cfg.att_bandwidth is not None else min(max(wa, 2.0), 30.0)
        wy = cfg.yaw_bandwidth if cfg.yaw_bandwidth is not None else min(max(wy, 0.5), 15.0)
        wp = cfg.pos_bandwidth if cfg.pos_bandwidth is not None else min(wa / cfg.pos_ratio, cfg.pos_max)
        return {"att_bandwidth": wa, "yaw_bandwidth": wy, "pos_bandwidth": wp, "hover_u2": float(np.max(q_hover)),
                "hover_margin_u2": margin, "acc_max_roll": acc_max[0], "acc_max_pitch": acc_max[1],
                "acc_max_yaw": acc_max[2]}

    def gains(self) -> dict[str, float]:
        """The gains in use: bandwidths [rad/s] and the authority figures they were scaled from
        (``acc_max_*`` [rad/s^2], hover ``u^2`` and its margin to the command limits)."""
        return dict(self._gains)

    def reset(self) -> None:
        """Clear the z integrator."""
        self._iz = 0.0

    # ------------------------------------------------------------------ per-step path
    def command(self, s: Sequence[float], r: Sequence[float]) -> tuple[float, float, float, float]:
        """Commands ``(u1, u2, u3, u4)`` in [0, 1] for state ``s`` (12 floats, model convention) and reference row
        ``r = (x, y, z, vx, vy, vz, ax, ay, az, psi, dpsi, ddpsi)`` (see :meth:`Reference.rows`).

        Advances the z integrator by ``dt``. Plain Python floats only.
        """
        x, y, z, vx, vy, vz, ph, th, ps, w1, w2, w3 = s
        rx, ry, rz, rvx, rvy, rvz, rax, ray, raz, rpsi, rdpsi, rddpsi = r
        p = self.nominal
        kp, kd = self._kp_xy, self._kd_xy
        ez = rz - z
        evz = rvz - vz
        # integrate a clipped error, and only while the vertical speed follows the reference: absorbs a
        # thrust-coefficient error (a slowly varying offset) without winding up while a step is being flown
        iz = self._iz
        if -0.3 < evz < 0.3:
            iz += self._ki_z * (ez if -0.2 < ez < 0.2 else (0.2 if ez > 0 else -0.2)) * self.dt
        if iz > self._iz_max:
            iz = self._iz_max
        elif iz < -self._iz_max:
            iz = -self._iz_max
        self._iz = iz
        # desired specific force (world) = acceleration + g e3
        fx = rax + kp * (rx - x) + kd * (rvx - vx)
        fy = ray + kp * (ry - y) + kd * (rvy - vy)
        fz = raz + kp * ez + kd * evz + iz + GRAVITY
        fzmin = self.config.min_thrust_accel * GRAVITY
        if fz < fzmin:
            fz = fzmin
        fh = math.sqrt(fx * fx + fy * fy)
        fhmax = fz * self._tan_tilt
        if fh > fhmax:
            sc = fhmax / fh
            fx *= sc
            fy *= sc
        sph, cph = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        sps, cps = math.sin(ps), math.cos(ps)
        # thrust along the current body z axis
        b3x = cph * sth * cps + sph * sps
        b3y = cph * sth * sps - sph * cps
        b3z = cph * cth
        T = p.m * (fx * b3x + fy * b3y + fz * b3z)
        if T < 0.0:
            T = 0.0
        # desired roll/pitch from the force direction in the *current* heading (a lagging yaw then does not
        # misdirect the thrust)
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        a = (fx * sps - fy * cps) / fn
        phd = math.asin(a if -1.0 < a < 1.0 else (1.0 if a > 0 else -1.0))
        thd = math.atan2(fx * cps + fy * sps, fz)
        # attitude loop -> desired Euler rates -> desired body rates (W = M^-1)
        dph = self._k_att * (phd - ph)
        dth = self._k_att * (thd - th)
        dps = self._k_yaw * ((rpsi - ps + math.pi) % (2.0 * math.pi) - math.pi) + rdpsi
        wd1 = dph - sth * dps
        wd2 = cph * dth + sph * cth * dps
        wd3 = -sph * dth + cph * cth * dps
        self.rate_setpoint = (wd1, wd2, wd3)
        # rate loop -> angular acceleration -> torque (nominal inertia, gyroscopic compensation)
        jx, jy, jz = p.Jx, p.Jy, p.Jz
        a1 = self._k_rate * (wd1 - w1)
        a2 = self._k_rate * (wd2 - w2)
        a3 = self._k_yrate * (wd3 - w3) + cph * cth * rddpsi
        if a3 > self._a3_max:  # yaw is the weakest axis: ask for at most a fraction of its authority
            a3 = self._a3_max
        elif a3 < -self._a3_max:
            a3 = -self._a3_max
        t1 = jx * a1 + (jz - jy) * w2 * w3
        t2 = jy * a2 + (jx - jz) * w1 * w3
        t3 = jz * a3 + (jy - jx) * w1 * w2
        # mixer: u^2 = C [T, t1, t2, t3]; give up yaw first (keeping u^2 inside [0.01, 0.98], i.e. u in
        # [0.1, 0.99], so that a yaw demand alone never drives a rotor to a limit), then clip to [0, 1]
        c = self._C
        q0 = c[0][0] * T + c[0][1] * t1 + c[0][2] * t2
        q1 = c[1][0] * T + c[1][1] * t1 + c[1][2] * t2
        q2 = c[2][0] * T + c[2][1] * t1 + c[2][2] * t2
        q3 = c[3][0] * T + c[3][1] * t1 + c[3][2] * t2
        y0, y1, y2, y3 = c[0][3] * t3, c[1][3] * t3, c[2][3] * t3, c[3][3] * t3
        k = 1.0
        for qb, qy in ((q0, y0), (q1, y1), (q2, y2), (q3, y3)):
            v = qb + qy
            if v > 0.98 and qy > 0.0:
                lim = (0.98 - qb) / qy
                if lim < k:
                    k = lim if lim > 0.0 else 0.0
            elif v < 0.01 and qy < 0.0:
                lim = (0.01 - qb) / qy
                if lim < k:
                    k = lim if lim > 0.0 else 0.0
        out = []
        for qb, qy in ((q0, y0), (q1, y1), (q2, y2), (q3, y3)):
            v = qb + k * qy
            out.append(0.0 if v <= 0.0 else (1.0 if v >= 1.0 else math.sqrt(v)))
        return out[0], out[1], out[2], out[3]


DEFAULT_SETPOINT_POS_BANDWIDTH = 1.5
"""Position-loop bandwidth [rad/s] of :class:`SetpointController` when ``ControllerConfig.pos_bandwidth`` is None:
the FMU's own attitude loop is unknown to quadflow, so the outer loop stays slow (a first-order attitude response
of 0.125 s costs it 11 deg of phase)."""

DEFAULT_SETPOINT_YAW_BANDWIDTH = 2.0
"""Yaw-loop gain [1/s] of :class:`SetpointController` for yaw-rate set-points when ``yaw_bandwidth`` is None."""


class SetpointController:
    """The outer loops of :class:`Controller` alone, for a plant that closes its own attitude loop.

    The position loop (PD + integral on z, reference feed-forward, tilt limit; the same law as
    :meth:`Controller.command`) gives the desired specific force; from it come the collective thrust command along
    the current body z axis and the roll/pitch set-points in the current heading. Yaw is passed as the reference
    angle (``yaw_mode="angle"``) or as a yaw-rate set-point ``k (psi_ref - psi) + psi_ref'`` (``"rate"``).

    Parameters
    ----------
    config
        :class:`ControllerConfig`; ``pos_bandwidth`` (default :data:`DEFAULT_SETPOINT_POS_BANDWIDTH`),
        ``yaw_bandwidth`` (default :data:`DEFAULT_SETPOINT_YAW_BANDWIDTH`), ``damping``, ``z_integral``,
        ``max_tilt`` and ``min_thrust_accel`` are used; ``nominal`` is not (no rotor-level model is needed).
    dt
        Control period [s] (the z integrator).
    hover_thrust
        The thrust command that holds the vehicle in hover (the mapping's ``hover_thrust`` or found by trimming);
        for a thrust input in newtons, the weight m g.
    thrust_curve
        ``"linear"``: thrust proportional to the command (command = hover * f / g); ``"quadratic"``: thrust
        proportional to its square (command = hover * sqrt(f / g)); ``f`` the specific thrust asked for.
    yaw_mode
        ``"angle"`` or ``"rate"``.
    bounds
        Optional (low, high) per output (thrust, phi, theta, yaw) in the plant's model units; outputs are clamped.
    """

    def __init__(self, config: ControllerConfig | None = None, dt: float = 0.01, *, hover_thrust: float,
                 thrust_curve: str = "linear", yaw_mode: str = "angle",
                 bounds: Sequence[tuple[float, float]] | None = None) -> None:
        cfg = config if config is not None else ControllerConfig()
        if not isinstance(cfg, ControllerConfig):
            raise ConfigError(f"controller config must be a ControllerConfig, got {type(cfg).__name__}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt must be finite and > 0, got {dt!r}")
        if not (isinstance(hover_thrust, (int, float)) and math.isfinite(hover_thrust) and hover_thrust > 0):
            raise ConfigError(f"hover_thrust must be a finite number > 0, got {hover_thrust!r}")
        if thrust_curve not in ("linear", "quadratic"):
            raise ConfigError(f"thrust_curve must be 'linear' or 'quadratic', got {thrust_curve!r}")
        if yaw_mode not in ("angle", "rate"):
            raise ConfigError(f"yaw_mode must be 'angle' or 'rate', got {yaw_mode!r}")
        self.config = cfg
        self.dt = float(dt)
        self.hover_thrust = float(hover_thrust)
        self.thrust_curve = thrust_curve
        self.yaw_mode = yaw_mode
        b = list(bounds) if bounds is not None else [(-math.inf, math.inf)] * 4
        if len(b) != 4:
            raise ConfigError(f"bounds must give (low, high) for 4 outputs, got {len(b)}")
        self.bounds = [(float(lo), float(hi)) for lo, hi in b]
        wp = cfg.pos_bandwidth if cfg.pos_bandwidth is not None else min(DEFAULT_SETPOINT_POS_BANDWIDTH, cfg.pos_max)
        wy = cfg.yaw_bandwidth if cfg.yaw_bandwidth is not None else DEFAULT_SETPOINT_YAW_BANDWIDTH
        self._gains = {"pos_bandwidth": wp, "yaw_bandwidth": wy, "hover_thrust": self.hover_thrust}
        self._kp = wp * wp
        self._kd = 2.0 * cfg.damping * wp
        self._ki_z = cfg.z_integral * wp ** 3
        self._k_yaw = wy
        self._tan_tilt = math.tan(cfg.max_tilt)
        self._iz = 0.0
        self._iz_max = 0.5 * GRAVITY

    def gains(self) -> dict[str, float]:
        """Position and yaw bandwidths [rad/s] and the hover thrust command in use."""
        return dict(self._gains)

    def reset(self) -> None:
        """Clear the z integrator."""
        self._iz = 0.0

    def command(self, s: Sequence[float], r: Sequence[float]) -> tuple[float, float, float, float]:
        """``(thrust, phi_sp, theta_sp, yaw_sp)`` for state ``s`` (12, model convention) and reference row ``r``
        (see :meth:`Reference.rows`); clamped to :attr:`bounds`. Advances the z integrator by ``dt``."""
        x, y, z, vx, vy, vz, ph, th, ps, _w1, _w2, _w3 = s
        rx, ry, rz, rvx, rvy, rvz, rax, ray, raz, rpsi, rdpsi, _rddpsi = r
        kp, kd = self._kp, self._kd
        ez = rz - z
        evz = rvz - vz
        iz = self._iz
        # integrate only near the reference (a slowly varying thrust error: battery, drag, the trim's miss), so a
        # step of the reference does not wind it up
        if -0.1 < evz < 0.1 and -0.1 < ez < 0.1:
            iz += self._ki_z * ez * self.dt
        iz = min(max(iz, -self._iz_max), self._iz_max)
        self._iz = iz
        fx = rax + kp * (rx - x) + kd * (rvx - vx)
        fy = ray + kp * (ry - y) + kd * (rvy - vy)
        fz = raz + kp * ez + kd * evz + iz + GRAVITY
        fz = max(fz, self.config.min_thrust_accel * GRAVITY)
        fh = math.sqrt(fx * fx + fy * fy)
        fhmax = fz * self._tan_tilt
        if fh > fhmax:
            fx *= fhmax / fh
            fy *= fhmax / fh
        sph, cph = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        sps, cps = math.sin(ps), math.cos(ps)
        f = max(fx * (cph * sth * cps + sph * sps) + fy * (cph * sth * sps - sph * cps) + fz * cph * cth, 0.0)
        ratio = f / GRAVITY
        thrust = self.hover_thrust * (ratio if self.thrust_curve == "linear" else math.sqrt(ratio))
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        a = (fx * sps - fy * cps) / fn
        phd = math.asin(a if -1.0 < a < 1.0 else (1.0 if a > 0 else -1.0))
        thd = math.atan2(fx * cps + fy * sps, fz)
        if self.yaw_mode == "angle":
            yaw = rpsi
        else:
            yaw = self._k_yaw * ((rpsi - ps + math.pi) % (2.0 * math.pi) - math.pi) + rdpsi
        out = []
        for v, (lo, hi) in zip((thrust, phd, thd, yaw), self.bounds):
            out.append(lo if v < lo else (hi if v > hi else v))
        return out[0], out[1], out[2], out[3]
