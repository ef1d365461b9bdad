"""Command excitation for identification: seeded multisine or band-limited noise added to the four commands.

Excitation (:class:`Excitation`): seeded multisine or band-limited noise added to the four commands (before
saturation) to enrich the data for identification. Off by default (see :data:`DEFAULT_EXCITATION_NOTE`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validate import check_number
from ..errors import ConfigError

__all__ = ["DEFAULT_EXCITATION_NOTE", "Excitation"]

DEFAULT_EXCITATION_NOTE = (
    "No command excitation by default. The paper mission's figure-eight, yaw sweep and heave already excite "
    "roll, pitch, yaw and heave through the closed loop, and added excitation barely improves identifiability: "
    "the Cramer-Rao bound of the five groups (output error on x y z phi theta psi with the default noise, 1 s "
    "windows with free initial states, Table 1) is 0.39 / 0.74 / 1.7 / 1.3 / 2.9 % without excitation, changes "
    "by at most 5 % of those values with a 0.01-0.02 RMS multisine (0.5-8 Hz or 0.2-3 Hz) or band-limited noise "
    "on the commands, and by 6-12 % with a 0.05 RMS multisine (which takes the commands to 0.26-0.93). Pass "
    "Excitation(...) to fly() to add it anyway (e.g. for a mission of your own)."
)
"""Why :func:`quadflow.sources.cosim.fly` adds no excitation unless asked (measured on this code)."""



@dataclass(frozen=True)
class Excitation:
    """Persistent excitation added to the four commands (before saturation to [0, 1]).

    Attributes
    ----------
    kind
        ``"multisine"`` (sum of ``n_freqs`` sines log-spaced in [f_min, f_max], random phases per rotor) or
        ``"noise"`` (Gaussian noise band-limited to [f_min, f_max] by an FFT mask).
    amplitude
        RMS of the added signal per rotor, in command units (e.g. 0.02 = 2 % of full command).
    f_min, f_max
        Band [Hz]; ``f_max`` must be below the Nyquist frequency of the flight.
    n_freqs
        Number of sines (multisine only).
    t_start
        Excitation starts at this time [s] (ramped in over 0.5 s), e.g. after take-off.
    seed
        Seed of the excitation's own numpy Generator (independent of the measurement-noise seed, so that
        the flown trajectory does not change with the noise draw).
    """

    kind: str = "multisine"
    amplitude: float = 0.02
    f_min: float = 0.5
    f_max: float = 8.0
    n_freqs: int = 12
    t_start: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("multisine", "noise"):
            raise ConfigError(f"Excitation.kind must be 'multisine' or 'noise', got {self.kind!r}")
        for nm in ("amplitude", "f_min", "f_max", "t_start"):
            check_number(getattr(self, nm), f"Excitation.{nm}", lo=0.0)
        if not self.f_max > self.f_min > 0:
            raise ConfigError(f"Excitation needs 0 < f_min < f_max, got f_min={self.f_min!r}, f_max={self.f_max!r}")
        check_number(self.n_freqs, "Excitation.n_freqs", lo=1, integer=True)

    def signal(self, n: int, dt: float) -> np.ndarray:
        """The added commands, shape (n, 4), at ``t_k = k dt``."""
        if self.f_max >= 0.5 / dt:
            raise ConfigError(f"Excitation.f_max={self.f_max} Hz must be below the Nyquist frequency {0.5 / dt:g} Hz")
        rng = np.random.default_rng(self.seed)
        t = np.arange(n) * dt
        if self.kind == "multisine":
            f = np.geomspace(self.f_min, self.f_max, self.n_freqs)
            ph = rng.uniform(0.0, 2.0 * np.pi, size=(4, self.n_freqs))
            sig = np.sin(2.0 * np.pi * f[None, None, :] * t[:, None, None] + ph[None, :, :]).sum(axis=2)
        else:
            white = rng.standard_normal((n, 4))
            spec = np.fft.rfft(white, axis=0)
            fr = np.fft.rfftfreq(n, dt)
            spec[(fr < self.f_min) | (fr > self.f_max)] = 0.0
            sig = np.fft.irfft(spec, n=n, axis=0)
        rms = np.sqrt(np.mean(sig**2, axis=0))
        sig = sig / np.where(rms > 0, rms, 1.0) * self.amplitude
        env = np.clip((t - self.t_start) / 0.5, 0.0, 1.0)
        return sig * env[:, None]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "amplitude": self.amplitude, "f_min": self.f_min, "f_max": self.f_max,
                "n_freqs": self.n_freqs, "t_start": self.t_start, "seed": self.seed}
