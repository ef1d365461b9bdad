"""Flight: the common input/state dataset every source produces and every identifier consumes (DESIGN.md §5).

A Flight is one mission (an airborne segment) sampled uniformly in time:

- ``t`` (N,) float64 seconds from the start of the segment, strictly increasing, uniform step ``dt``.
- ``inputs`` DataFrame (N, 4) ``u1..u4``: commands held (zero-order hold) over ``[t_k, t_k + dt)``.
- ``states`` DataFrame (N, 12) in the model convention (:data:`quadflow.model.STATE_NAMES`): the truth for a
  simulation, the autopilot's own estimate for a log (``meta.state_source``). A column the source lacks is NaN.
- ``measurements`` DataFrame (N, any): noisy measured channels, kept apart from the states. A channel named like
  a state (``x``, ``phi``, ``w1``...) measures that state in the model convention; other names (``acc_x``,
  ``battery_voltage``...) carry their unit in ``meta.units``.
- ``meta`` :class:`FlightMeta`: source, vehicle, rotor layout, input kind, frame, units, rate, noise, known and
  true parameters, segment span, references.
- ``streams`` (optional) mapping name -> :class:`Stream`: channels kept at their *native* rate with their own
  timestamps (segment time, model frames: e.g. ``gyro`` FLU rad/s, ``acc`` FLU specific force, ``motors`` the
  commands u1..u4 at the motor-output sample times), for identifiers that need the fastest signals of a log
  rather than the uniform grid. Absent for most simulations; saved in the same ``.npz``.

Files: ``Flight.save(path)`` writes one ``.npz`` holding float64 arrays and a JSON metadata string;
``Flight.load`` reads it with ``allow_pickle=False``: loading a Flight never executes code. Writes are atomic.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ._atomic import atomic_write
from ._validate import check_number
from .errors import ConfigError, FlightError
from .model import INPUT_NAMES, OUTPUT_NAMES, STATE_NAMES, STATE_UNITS
from .params import PARAM_NAMES, PLUS_PAPER, QuadParams, RotorLayout, check_names

FORMAT_VERSION = 1

KNOWN_UNITS: frozenset[str] = frozenset({
    "s", "m", "m/s", "m/s^2", "rad", "rad/s", "rad/s^2", "1", "V", "A", "Pa", "degC", "rpm", "us", "N", "N*m",
    "kg", "kg*m^2", "T", "gauss",
})
"""Units a channel may carry ("1" is dimensionless, e.g. a normalised command)."""

SOURCE_KINDS: frozenset[str] = frozenset({
    "fmu", "python_model", "tlog", "dataflash_bin", "dataflash_log", "ulog", "flight_file", "synthetic",
})
INPUT_KINDS: frozenset[str] = frozenset({"normalized", "rotor_speed", "setpoint"})
STATE_SOURCES: frozenset[str] = frozenset({"truth", "autopilot_estimate", "none"})

FRAME_DESCRIPTION = (
    "world: z up, gravity along -z (logs: NED rotated by pi about x, i.e. North-West-Up); body: Front-Left-Up; "
    "Euler ZYX (phi, theta, psi)"
)


@dataclass(frozen=True)
class FlightMeta:
    """Metadata that travels with a Flight.

    Attributes
    ----------
    source_file
        Path of the file the data came from ("" for an in-memory simulation).
    source_kind
        One of :data:`SOURCE_KINDS`.
    vehicle
        Free text (autopilot, firmware, frame, FMU name).
    layout
        The rotor layout the commands u1..u4 refer to.
    input_kind
        "normalized" (command in [0, 1]), "rotor_speed" (rad/s) or "setpoint" (thrust command and attitude
        set-points of an FMU that closes its own attitude loop; units in ``units``).
    sample_rate
        [Hz], ``1/dt``.
    units
        Unit of every column of inputs, states and measurements (filled with the defaults when omitted).
    noise
        Measurement noise standard deviation per measured channel, in that channel's unit.
    noise_estimated
        True when ``noise`` was estimated from the data (logs), False when known (simulation).
    noise_method
        How each estimated sigma of ``noise`` was obtained, per channel (e.g. "third differences (white)",
        "floor: float32 resolution, channel smooth (...)", "rounding: 0.01 step"; see
        :func:`quadflow.numerics.noise_estimates`); empty when the noise is known.
    known_params
        Parameters the user or source asserts as known (names of :data:`quadflow.params.PARAM_NAMES`).
    true_params
        The truth, for simulations; None for real flights.
    segment
        ``(t_start, t_end)`` of the segment in the source's own clock [s].
    state_source
        "truth", "autopilot_estimate" or "none".
    frame
        Description of the frames (always the model convention after conversion at the edge).
    thrust_curve
        How the commands were derived from the source's raw outputs (e.g. {"kind": "ardupilot", "expo": 0.65}).
    references
        Independent estimates worth comparing with (e.g. {"MOT_THST_HOVER": 0.475}).
    gaps
        ``(t_start, t_end)`` intervals (segment time) where the source had no data and values were held.
    mission
        Name of the mission flown, or the segment label.
    notes
        Human-readable remarks (limits of the data, conversions made).
    extra
        Any other JSON-serialisable facts.
    """

    source_file: str = ""
    source_kind: str = "synthetic"
    vehicle: str = ""
    layout: RotorLayout = PLUS_PAPER
    input_kind: str = "normalized"
    sample_rate: float = 0.0
    units: Mapping[str, str] = field(default_factory=dict)
    noise: Mapping[str, float] = field(default_factory=dict)
    noise_estimated: bool = False
    noise_method: Mapping[str, str] = field(default_factory=dict)
    known_params: Mapping[str, float] = field(default_factory=dict)
    true_params: QuadParams | None = None
    segment: tuple[float, float] = (0.0, 0.0)
    state_source: str = "truth"
    frame: str = FRAME_DESCRIPTION
    thrust_curve: Mapping[str, Any] = field(default_factory=dict)
    references: Mapping[str, Any] = field(default_factory=dict)
    gaps: tuple[tuple[float, float], ...] = ()
    mission: str = ""
    notes: tuple[str, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_json_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["layout"] = self.layout.to_dict()
        d["true_params"] = None if self.true_params is None else self.true_params.as_dict()
        d["units"] = dict(self.units)
        d["noise"] = {k: float(v) for k, v in self.noise.items()}
        d["noise_method"] = {str(k): str(v) for k, v in self.noise_method.items()}
        d["known_params"] = {k: float(v) for k, v in self.known_params.items()}
        d["thrust_curve"] = dict(self.thrust_curve)
        d["references"] = dict(self.references)
        d["extra"] = dict(self.extra)
        d["segment"] = [float(x) for x in self.segment]
        d["gaps"] = [[float(a), float(b)] for a, b in self.gaps]
        d["notes"] = list(self.notes)
        return d

    @classmethod
    def from_json_dict(cls, d: Mapping[str, Any]) -> FlightMeta:
        check_names(d.keys(), [f.name for f in fields(cls)], what="Flight metadata field")
        kw = dict(d)
        if "layout" in kw:
            kw["layout"] = RotorLayout.from_dict(kw["layout"])
        if kw.get("true_params") is not None:
            kw["true_params"] = QuadParams.from_dict(kw["true_params"])
        if "segment" in kw:
            kw["segment"] = tuple(float(x) for x in kw["segment"])
        if "gaps" in kw:
            kw["gaps"] = tuple((float(a), float(b)) for a, b in kw["gaps"])
        if "notes" in kw:
            kw["notes"] = tuple(kw["notes"])
        return cls(**kw)


@dataclass(frozen=True)
class Stream:
    """One channel group at its native rate: ``t`` (n,) [s] segment time, strictly increasing; ``v`` (n, k);
    ``names`` (k,) column names; ``unit`` (one of :data:`KNOWN_UNITS`); ``source`` where it came from."""

    t: np.ndarray
    v: np.ndarray
    names: tuple[str, ...]
    unit: str = "1"
    source: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        v = np.asarray(self.v, dtype=np.float64)
        if v.ndim == 1:
            v = v.reshape(-1, 1)
        names = tuple(str(x) for x in self.names)
        if v.ndim != 2 or v.shape[0] != t.shape[0] or v.shape[1] != len(names):
            raise FlightError(f"stream {self.source or names}: t {t.shape}, values {v.shape} and names {names} "
                              "do not agree")
        if t.size and (not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0)):
            raise FlightError(f"stream {self.source or names}: time must be finite and strictly increasing")
        if self.unit not in KNOWN_UNITS:
            raise FlightError(f"stream {self.source or names}: unknown unit {self.unit!r}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "v", v)
        object.__setattr__(self, "names", names)

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def median_rate(self) -> float:
        d = np.diff(self.t)
        return float(1.0 / np.median(d)) if d.size else 0.0

    def window(self, t0: float, t1: float, shift: float = 0.0) -> Stream:
        """Samples with ``t0 <= t <= t1``, time minus ``shift``."""
        m = (self.t >= t0 - 1e-12) & (self.t <= t1 + 1e-12)
        return Stream(self.t[m] - shift, self.v[m], self.names, self.unit, self.source)


class Flight:
    """One mission: uniform time base, inputs, states, measurements and metadata (see module docstring).

    Construct with arrays or DataFrames; the constructor validates and raises :class:`FlightError` naming the
    column and the problem. Instances are treated as immutable: methods return new Flights.
    """

    def __init__(
        self,
        t: Sequence[float] | np.ndarray,
        inputs: pd.DataFrame | np.ndarray,
        states: pd.DataFrame | np.ndarray | None = None,
        measurements: pd.DataFrame | Mapping[str, np.ndarray] | None = None,
        meta: FlightMeta | None = None,
        *,
        time_tolerance: float = 1e-6,
        streams: Mapping[str, Stream] | None = None,
    ) -> None:
        meta = meta if meta is not None else FlightMeta()
        st: dict[str, Stream] = {}
        for sk, sv in (streams or {}).items():
            if not isinstance(sv, Stream):
                raise FlightError(f"stream {sk!r} must be a quadflow.flight.Stream, got {type(sv).__name__}")
            if not str(sk) or "/" in str(sk):
                raise FlightError(f"stream name {sk!r} must be non-empty and contain no '/'")
            st[str(sk)] = sv
        self._streams = st
        tt = np.asarray(t, dtype=np.float64).reshape(-1)
        n = tt.shape[0]
        self._t = tt
        self._inputs = _frame(inputs, INPUT_NAMES, n, "inputs")
        self._states = _frame(states, STATE_NAMES, n, "states", allow_missing=True)
        if measurements is None:
            meas = pd.DataFrame(index=range(n))
        else:
            items = measurements.items()
            cols = {}
            for k, v in items:
                try:
                    arr = np.asarray(v, dtype=np.float64).reshape(-1)
                except (TypeError, ValueError):
                    raise FlightError(f"measurement column {k!r} is not numeric") from None
                if arr.shape[0] != n:
                    raise FlightError(f"measurement column {k!r} has {arr.shape[0]} rows but t has {n} samples")
                cols[str(k)] = arr
            meas = pd.DataFrame(cols, index=range(n))
        self._meas = meas
        units = {**{c: "1" for c in INPUT_NAMES}, **STATE_UNITS}
        if meta.input_kind == "rotor_speed":
            units.update({c: "rad/s" for c in INPUT_NAMES})
        for c in meas.columns:
            if c in STATE_UNITS:
                units[c] = STATE_UNITS[c]
        units.update(meta.units)
        dt = float(np.median(np.diff(tt))) if n > 1 else 0.0
        rate = 1.0 / dt if dt > 0 else 0.0
        self.meta = replace(meta, units=units, sample_rate=rate if meta.sample_rate == 0.0 else meta.sample_rate)
        self._validate(time_tolerance)

    # ------------------------------------------------------------------ validation
    def _validate(self, tol: float) -> None:
        t = self._t
        m = self.meta
        where = f" (source {m.source_file})" if m.source_file else ""
        if t.shape[0] < 2:
            raise FlightError(f"a Flight needs at least 2 samples, got {t.shape[0]}{where}")
        if not np.all(np.isfinite(t)):
            raise FlightError(f"time column t holds NaN or inf at index {int(np.argmin(np.isfinite(t)))}{where}")
        d = np.diff(t)
        if np.any(d <= 0):
            i = int(np.argmax(d <= 0))
            raise FlightError(f"time is not strictly increasing at index {i + 1} (t={t[i]}, then {t[i + 1]}){where}")
        dt = float(np.median(d))
        if np.max(np.abs(d - dt)) > tol * max(1.0, dt) + 1e-9 * dt:
            i = int(np.argmax(np.abs(d - dt)))
            raise FlightError(f"time base is not uniform: step {d[i]!r} s at index {i} vs median {dt!r} s{where}; "
                              "resample to a uniform grid first")
        if abs(m.sample_rate * dt - 1.0) > 1e-6:
            raise FlightError(f"meta.sample_rate {m.sample_rate} Hz disagrees with the time step {dt} s{where}")
        for name, df, nan_ok in (("inputs", self._inputs, False), ("measurements", self._meas, True)):
            arr = df.to_numpy(dtype=np.float64)
            if arr.size and not nan_ok and not np.all(np.isfinite(arr)):
                r, c = np.argwhere(~np.isfinite(arr))[0]
                raise FlightError(f"{name} column {df.columns[c]!r} holds NaN or inf at index {r} (t={t[r]}){where}")
            if arr.size and nan_ok and np.any(np.isinf(arr)):
                r, c = np.argwhere(np.isinf(arr))[0]
                raise FlightError(f"{name} column {df.columns[c]!r} holds inf at index {r}{where}")
        st = self._states.to_numpy()
        if np.any(np.isinf(st)):
            r, c = np.argwhere(np.isinf(st))[0]
            raise FlightError(f"states column {STATE_NAMES[c]!r} holds inf at index {r}{where}")
        for c in self._states.columns:
            col = self._states[c].to_numpy()
            if np.any(np.isnan(col)) and not np.all(np.isnan(col)):
                i = int(np.argmax(np.isnan(col)))
                raise FlightError(f"states column {c!r} is partly NaN (first at index {i}, t={t[i]}){where}; a state "
                                  "is either available throughout the segment or absent (all NaN)")
        for c, u in m.units.items():
            if u not in KNOWN_UNITS:
                raise FlightError(f"column {c!r} has unknown unit {u!r}{where}; known units: {sorted(KNOWN_UNITS)}")
        for c in self._meas.columns:
            if c not in m.units:
                raise FlightError(f"measurement column {c!r} has no unit in meta.units{where}")
        if m.source_kind not in SOURCE_KINDS:
            raise FlightError(f"meta.source_kind {m.source_kind!r} is not one of {sorted(SOURCE_KINDS)}")
        if m.input_kind not in INPUT_KINDS:
            raise FlightError(f"meta.input_kind {m.input_kind!r} is not one of {sorted(INPUT_KINDS)}")
        if m.state_source not in STATE_SOURCES:
            raise FlightError(f"meta.state_source {m.state_source!r} is not one of {sorted(STATE_SOURCES)}")
        try:
            check_names(m.known_params.keys(), PARAM_NAMES, what="known parameter")
        except ConfigError as e:
            raise FlightError(f"meta.known_params: {e}{where}") from None
        for k, v in m.noise.items():
            if k not in self._meas.columns and k not in STATE_NAMES:
                raise FlightError(f"meta.noise names channel {k!r}, which is neither a measurement nor a state")
            try:
                check_number(v, f"meta.noise[{k!r}]", lo=0.0)
            except ConfigError as e:
                raise FlightError(f"{e}{where}") from None
        for k, how in m.noise_method.items():
            if k not in self._meas.columns and k not in STATE_NAMES:
                raise FlightError(f"meta.noise_method names channel {k!r}, which is neither a measurement nor a "
                                  "state")
            if not isinstance(how, str):
                raise FlightError(f"meta.noise_method[{k!r}] must be a string, got {type(how).__name__}")

    # ------------------------------------------------------------------ accessors
    @property
    def t(self) -> np.ndarray:
        """Time (N,) [s] from the segment start."""
        return self._t

    @property
    def n(self) -> int:
        return int(self._t.shape[0])

    @property
    def dt(self) -> float:
        """Sample interval [s]."""
        return 1.0 / self.meta.sample_rate

    @property
    def duration(self) -> float:
        return float(self._t[-1] - self._t[0])

    @property
    def inputs(self) -> pd.DataFrame:
        return self._inputs.copy()

    @property
    def states(self) -> pd.DataFrame:
        return self._states.copy()

    @property
    def measurements(self) -> pd.DataFrame:
        return self._meas.copy()

    @property
    def streams(self) -> dict[str, Stream]:
        """Native-rate channels (name -> :class:`Stream`); empty when the source kept none."""
        return dict(self._streams)

    @property
    def U(self) -> np.ndarray:
        """Commands (N, 4)."""
        return self._inputs.to_numpy(dtype=np.float64)

    @property
    def S(self) -> np.ndarray:
        """States (N, 12) (NaN columns where the source lacks a state)."""
        return self._states.to_numpy(dtype=np.float64)

    def available_states(self) -> tuple[str, ...]:
        return tuple(c for c in STATE_NAMES if not np.all(np.isnan(self._states[c].to_numpy())))

    def observed_channels(self) -> tuple[str, ...]:
        """State names for which the flight holds data an identifier may fit, in model order.

        A channel is observed when it is measured (a column of ``measurements`` named like the state), or when the
        states are the source's own estimate (``meta.state_source == "autopilot_estimate"``: a log) and the state
        column holds data. The states of a simulation are its truth: they are never observations.
        """
        states_are_data = self.meta.state_source == "autopilot_estimate"
        avail = set(self.available_states()) if states_are_data else set()
        meas = {c for c in self._meas.columns if c in STATE_NAMES
                and not np.all(np.isnan(self._meas[c].to_numpy(dtype=np.float64)))}
        return tuple(c for c in STATE_NAMES if c in meas or c in avail)

    def observations(self, channels: Sequence[str] = OUTPUT_NAMES) -> tuple[np.ndarray, np.ndarray]:
        """The data an identifier fits: ``(Y, sigma)``, Y (N, k) and noise sigma (k,) for ``channels`` (state names).

        Each channel comes from ``measurements`` when measured there, else from ``states`` when those are the
        source's own estimate (a log's autopilot estimate; see :meth:`observed_channels`). A simulation's states
        are its truth and are never returned. Sigma is ``meta.noise`` of that channel, 0 when unknown. Raises
        FlightError when a channel is not observed.
        """
        cols, sig = [], []
        observed = self.observed_channels()
        for c in channels:
            if c not in STATE_NAMES:
                raise FlightError(f"observation channel {c!r} is not a state name {STATE_NAMES}")
            if c in self._meas.columns:
                cols.append(self._meas[c].to_numpy(dtype=np.float64))
            elif c in observed:
                cols.append(self._states[c].to_numpy(dtype=np.float64))
            else:
                what = ("a simulation's states are its truth, not data" if self.meta.state_source == "truth"
                        else f"states available: {list(self.available_states())}")
                raise FlightError(f"flight has no data for {c!r} (measured: {list(self._meas.columns)}; {what})")
            sig.append(float(self.meta.noise.get(c, 0.0)))
        return np.column_stack(cols), np.asarray(sig)

    def slice(self, t0: float, t1: float) -> Flight:
        """The samples with ``t0 <= t <= t1``, time re-based to start at 0, segment span updated."""
        mask = (self._t >= t0 - 1e-12) & (self._t <= t1 + 1e-12)
        idx = np.flatnonzero(mask)
        if idx.size < 2:
            raise FlightError(f"slice [{t0}, {t1}] s holds fewer than 2 samples of a {self.duration:.3f} s flight")
        start = float(self._t[idx[0]])
        seg0 = self.meta.segment[0] + start
        seg = (seg0, seg0 + float(self._t[idx[-1]] - start))
        gaps = tuple((a - start, b - start) for a, b in self.meta.gaps
                     if b >= self._t[idx[0]] and a <= self._t[idx[-1]])
        t_end = float(self._t[idx[-1]])
        streams = {k: s.window(start, t_end, shift=start) for k, s in self._streams.items()}
        return Flight(self._t[idx] - start, self._inputs.iloc[idx], self._states.iloc[idx], self._meas.iloc[idx],
                      replace(self.meta, segment=seg, gaps=gaps), streams=streams)

    def with_meta(self, **changes: Any) -> Flight:
        """A copy with metadata fields changed (validated)."""
        return Flight(self._t, self._inputs, self._states, self._meas, replace(self.meta, **changes),
                      streams=self._streams)

    def with_streams(self, streams: Mapping[str, Stream]) -> Flight:
        """A copy whose native-rate streams are ``streams`` (replacing any it had)."""
        return Flight(self._t, self._inputs, self._states, self._meas, self.meta, streams=streams)

    def to_frame(self) -> pd.DataFrame:
        """One table: t, u1..u4, the 12 states, and measurements prefixed ``meas_``."""
        parts = [pd.DataFrame({"t": self._t}), self._inputs.reset_index(drop=True),
                 self._states.reset_index(drop=True), self._meas.add_prefix("meas_").reset_index(drop=True)]
        return pd.concat(parts, axis=1)

    def __repr__(self) -> str:
        m = self.meta
        return (f"Flight({m.source_kind} {m.mission or m.source_file!s}, n={self.n}, {self.duration:.2f} s at "
                f"{m.sample_rate:g} Hz, layout={m.layout.name}, measured={list(self._meas.columns)})")

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the Flight to ``path`` (a ``.npz`` file; atomic: a failed write leaves no partial file)."""
        path = Path(path)
        header = {"format": "quadflow.flight", "version": FORMAT_VERSION, "meta": self.meta.to_json_dict(),
                  "measurement_columns": list(self._meas.columns)}
        if self._streams:  # optional: files without streams are exactly those of earlier versions
            header["streams"] = {k: {"names": list(s.names), "unit": s.unit, "source": s.source}
                                 for k, s in self._streams.items()}
        arrays: dict[str, np.ndarray] = {  # numeric only: written, and read back, with allow_pickle=False
            "t": self._t,
            "inputs": self._inputs.to_numpy(dtype=np.float64),
            "states": self._states.to_numpy(dtype=np.float64),
            "measurements": self._meas.to_numpy(dtype=np.float64).reshape(self.n, len(self._meas.columns)),
            "header": np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8),
        }
        for i, st in enumerate(self._streams.values()):
            arrays[f"stream{i}_t"] = st.t
            arrays[f"stream{i}_v"] = st.v
        return atomic_write(path, lambda fh: np.savez_compressed(fh, allow_pickle=False, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Flight:
        """Read a file written by :meth:`save` (never executes code: ``allow_pickle=False``)."""
        path = Path(path)
        if not path.is_file():
            raise FlightError(f"{path}: no such Flight file")
        try:
            with np.load(path, allow_pickle=False) as z:
                names = set(z.files)
                need = {"t", "inputs", "states", "measurements", "header"}
                if not need <= names:
                    raise FlightError(f"{path}: not a quadflow Flight file (missing arrays {sorted(need - names)})")
                header = json.loads(bytes(z["header"]).decode("utf-8"))
                t, u, s, meas = z["t"], z["inputs"], z["states"], z["measurements"]
                spec = header.get("streams") if isinstance(header, dict) else None
                if not isinstance(spec, dict):
                    spec = {}
                stream_arrays = {}
                for i, k in enumerate(spec):
                    if f"stream{i}_t" not in names or f"stream{i}_v" not in names:
                        raise FlightError(f"{path}: stream {k!r} is listed but its arrays are missing")
                    stream_arrays[k] = (z[f"stream{i}_t"], z[f"stream{i}_v"])
        except FlightError:
            raise
        except Exception as e:  # zipfile.BadZipFile, ValueError, OSError, JSON errors
            raise FlightError(f"{path}: not a readable quadflow Flight file ({type(e).__name__}: {e})") from None
        if not isinstance(header, dict) or header.get("format") != "quadflow.flight":
            raise FlightError(f"{path}: not a quadflow Flight file (header format {header.get('format')!r})")
        if header.get("version") != FORMAT_VERSION:
            raise FlightError(f"{path}: Flight file version {header.get('version')!r}, this quadflow reads "
                              f"{FORMAT_VERSION}")
        try:
            meta = FlightMeta.from_json_dict(header["meta"])
            cols = list(header["measurement_columns"])
            measurements = pd.DataFrame(meas, columns=cols) if cols else None
            streams = {k: Stream(tv[0], tv[1], tuple(spec[k]["names"]), spec[k].get("unit", "1"),
                                 spec[k].get("source", "")) for k, tv in stream_arrays.items()}
            return cls(t, u, s, measurements, meta, streams=streams)
        except FlightError as e:
            raise FlightError(f"{path}: {e}") from None
        except Exception as e:
            raise FlightError(f"{path}: malformed Flight file ({type(e).__name__}: {e})") from None


def _frame(data: Any, names: Sequence[str], n: int, what: str, allow_missing: bool = False) -> pd.DataFrame:
    if data is None:
        if not allow_missing:
            raise FlightError(f"{what} are required")
        return pd.DataFrame(np.full((n, len(names)), np.nan), columns=list(names))
    if isinstance(data, pd.DataFrame):
        missing = [c for c in names if c not in data.columns]
        if missing and not allow_missing:
            raise FlightError(f"{what} are missing columns {missing}; need {list(names)}")
        extra = [c for c in data.columns if c not in names]
        if extra:
            raise FlightError(f"{what} have unknown columns {extra}; allowed: {list(names)}")
        out = pd.DataFrame({c: (data[c].to_numpy(dtype=np.float64) if c in data.columns else np.full(len(data), np.nan))
                            for c in names})
    else:
        arr = np.asarray(data, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != len(names):
            raise FlightError(f"{what} must have shape (N, {len(names)}) for columns {list(names)}, got {arr.shape}")
        out = pd.DataFrame(arr, columns=list(names))
    if len(out) != n:
        raise FlightError(f"{what} have {len(out)} rows but t has {n} samples")
    return out


def autopilot_text(autopilot: str, firmware: str) -> str:
    """The autopilot and its firmware in words, the autopilot named once: ``("PX4", "PX4 v1.14")`` and
    ``("PX4", "v1.14")`` both give ``"PX4 v1.14"`` (logs often repeat the name in their firmware string)."""
    autopilot, firmware = str(autopilot or "").strip(), str(firmware or "").strip()
    while autopilot and firmware.lower().startswith(autopilot.lower()) and (
            len(firmware) == len(autopilot) or not firmware[len(autopilot)].isalnum()):
        firmware = firmware[len(autopilot):].strip()
    return " ".join(x for x in (autopilot, firmware) if x)


def frame_text(frame: str) -> str:
    """A log's frame description without a repeated label: ``"Frame: QUAD/X"`` gives ``"QUAD/X"``."""
    f = str(frame or "").strip()
    while f.lower().startswith("frame:") or f.lower().startswith("frame "):
        f = f[6:].strip()
    return f


def vehicle_text(autopilot: str, firmware: str = "", board: str = "", frame: str = "") -> str:
    """``FlightMeta.vehicle`` for a log: ``"<autopilot> <firmware>; board <board>; frame <frame>"``, each part
    present only when known, the autopilot and the word frame never doubled (:func:`autopilot_text`,
    :func:`frame_text`)."""
    fr = frame_text(frame)
    return "; ".join(x for x in (autopilot_text(autopilot, firmware), board and f"board {board}",
                                 fr and f"frame {fr}") if x)


__all__ = ["FRAME_DESCRIPTION", "KNOWN_UNITS", "SOURCE_KINDS", "Flight", "FlightMeta", "Stream", "autopilot_text",
           "frame_text", "vehicle_text"]
