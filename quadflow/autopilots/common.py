"""What ArduPilot and PX4 share: MAVLink's MAV_TYPE names, the thrust curve ``(1 - e) a + e a^2`` and its
inverse, and matching a rotor layout to an autopilot's airframe (motor numbering)."""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..params import RotorLayout

MAV_TYPES = {0: "generic", 1: "fixed_wing", 2: "quadrotor", 3: "coaxial", 4: "helicopter", 6: "gcs",
             10: "ground_rover", 11: "surface_boat", 12: "submarine", 13: "hexarotor", 14: "octorotor",
             15: "tricopter", 19: "vtol_tailsitter_duorotor", 20: "vtol_tailsitter_quadrotor", 21: "vtol_tiltrotor",
             22: "vtol_fixedrotor", 23: "vtol_tailsitter", 29: "dodecarotor"}


def thrust_curve_inverse(thrust: np.ndarray, expo: float) -> np.ndarray:
    """Signal ``a`` in [0, 1] with ``(1 - expo) a + expo a^2 = thrust`` (ArduPilot and PX4 share this curve)."""
    thrust = np.asarray(thrust, dtype=float)
    if abs(expo) < 1e-9:
        return thrust.copy()
    disc = (1.0 - expo) ** 2 + 4.0 * expo * thrust
    return ((expo - 1.0) + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * expo)


@dataclass(frozen=True)
class Airframe:
    """An autopilot airframe the writers know: its own motor numbering and identifying parameters."""

    label: str
    layout: RotorLayout
    params: Mapping[str, float | int]
    text: str


def _same_rotor(a: tuple[float, float], sa: int, b: tuple[float, float], sb: int) -> bool:
    return sa == sb and abs(a[0] - b[0]) < 1e-6 and abs(a[1] - b[1]) < 1e-6


def match_airframe(layout: RotorLayout, frames: tuple[Airframe, ...], remap: bool,
                 what: str) -> tuple[Airframe, tuple[int, ...]]:
    """The frame and permutation ``perm`` with autopilot motor ``j`` = Flight rotor ``perm[j]``."""
    for fr in frames:
        ident = tuple(range(4))
        if all(_same_rotor(layout.xy[i], layout.yaw_sign[i], fr.layout.xy[i], fr.layout.yaw_sign[i]) for i in ident):
            return fr, ident
    for fr in frames:
        for perm in itertools.permutations(range(4)):
            if all(_same_rotor(layout.xy[perm[j]], layout.yaw_sign[perm[j]], fr.layout.xy[j], fr.layout.yaw_sign[j])
                   for j in range(4)):
                if remap:
                    return fr, tuple(perm)
                motors = ", ".join(f"{perm[j] + 1}->{j + 1}" for j in range(4))
                raise ConfigError(
                    f"{what}: the Flight's rotor layout {layout.name!r} is {fr.label} with other motor numbers "
                    f"(Flight rotor -> autopilot motor: {motors}); pass remap_motors=True to write it renumbered "
                    "as that frame, or fly the simulation with the autopilot's own layout")
    supported = ", ".join(f"{fr.label} ({fr.layout.name})" for fr in frames)
    raise ConfigError(f"{what}: the Flight's rotor layout {layout.name!r} (xy/d {layout.xy}, yaw_sign "
                      f"{layout.yaw_sign}) has no equivalent in this format; supported: {supported}")
