"""Damaged and hostile input for the log readers (issue 8), each with a small fixture made here.

Not a regular file (FIFO, device, folder, symlink loop, dangling link), flipped bytes in a DataFlash log and in a
ULog, gigabytes of zeros after a real log (a few MB here), logs cut at 10 % and 50 %, invalid PX4 / ArduPilot
position estimates, PX4's normalised CA_ROTOR geometry, and take-off / landing found from motion and thrust on a
synthetic log whose true edges are known. Every case checks the message names the file, and the CLI exit code.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from quadflow.cli import main
from quadflow.errors import LogReadError
from quadflow.flight import Flight
from quadflow.sources.logs import check_regular_file, format_info, ingest, inspect_log, read_log

REPO = Path(__file__).resolve().parents[1]
LOGS = REPO.parent / "shared" / "logs"
SAMPLES = REPO / "logs"


def _need(p: Path) -> Path:
    if not p.is_file():
        pytest.skip(f"log {p} not present")
    return p


@pytest.fixture
def watchdog() -> Iterator[None]:
    """Fail instead of hanging forever (a FIFO opened for reading blocks until a writer comes)."""
    def boom(signum: int, frame: object) -> None:
        raise TimeoutError("hung: the reader blocked")

    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(60)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


_CACHE: dict[str, tuple] = {}


def _clean(p: Path) -> tuple:
    key = str(p)
    if key not in _CACHE:
        t0 = time.perf_counter()
        flights = read_log(p)
        _CACHE[key] = (flights, time.perf_counter() - t0)
    return _CACHE[key]


# ---------------------------------------------------------------------------------------------------- not a file
@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes on this system")
def test_named_pipe_is_refused_everywhere(tmp_path: Path, watchdog: None, capsys: pytest.CaptureFixture) -> None:
    from quadflow.pipeline import load_source

    fifo = tmp_path / "flight.bin"
    os.mkfifo(fifo)
    for call in (read_log, inspect_log, load_source, lambda p: ingest(p, tmp_path / "out")):
        with pytest.raises(LogReadError, match="named pipe") as ei:
            call(fifo)
        assert "flight.bin" in str(ei.value)
    assert main(["info", str(fifo)]) == 1
    assert main(["identify", str(fifo), "--methods", "lsq", "--no-figures", "-o", str(tmp_path / "r")]) == 1
    assert main(["ingest", str(fifo), "-o", str(tmp_path / "i")]) == 1
    err = capsys.readouterr().err
    assert err.count("flight.bin: is a named pipe") == 3, err
    assert not (tmp_path / "r").exists() and not (tmp_path / "i").exists()


def test_symlink_loop_dangling_link_folder_missing(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    loop_a, loop_b = tmp_path / "a.bin", tmp_path / "b.bin"
    loop_a.symlink_to(loop_b)
    loop_b.symlink_to(loop_a)
    dangling = tmp_path / "gone.ulg"
    dangling.symlink_to(tmp_path / "never-there.ulg")
    folder = tmp_path / "folder.tlog"
    folder.mkdir()
    cases = [(loop_a, "symbolic-link loop"), (dangling, "dangling symbolic link"), (folder, "is a folder"),
             (tmp_path / "missing.bin", "no such file"), (tmp_path / "missing.bin" / "x.bin", "no such file")]
    for p, what in cases:
        with pytest.raises(LogReadError, match=what) as ei:
            read_log(p)
        assert str(p) in str(ei.value)
        assert main(["info", str(p)]) == 1
        assert what in capsys.readouterr().err
    assert "no such file" not in str(pytest.raises(LogReadError, check_regular_file, loop_a).value)
    # a symbolic link to a real log is a regular file
    good = tmp_path / "link.bin"
    good.symlink_to(_need(SAMPLES / "sample_ardupilot.bin"))
    assert check_regular_file(good) == good


@pytest.mark.skipif(not Path("/dev/null").exists(), reason="no /dev/null")
def test_device_is_refused(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(LogReadError, match="character device"):
        inspect_log("/dev/null")
    assert main(["identify", "/dev/null", "--methods", "lsq", "--no-figures"]) == 1
    assert "/dev/null: is a character device" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------- damage
def _flip(data: bytes, n: int, lo: int, hi: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    b = bytearray(data)
    for p in rng.integers(lo, hi, n):
        b[p] ^= int(rng.integers(1, 256))
    return bytes(b)


def test_dataflash_with_flipped_bytes_resynchronises(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _need(LOGS / "16.BIN")
    data = src.read_bytes()
    mid = len(data) // 2
    p = tmp_path / "flipped.bin"
    p.write_bytes(_flip(data, 1000, mid - 50_000, mid + 50_000, seed=8))  # 1,000 bytes at ~72 s of a 152 s log
    clean = inspect_log(src)
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    (f,) = read_log(p)
    # reading goes on after the damage: the whole flight, nearly every record
    rcou = next(int(line.split()[1]) for line in out.splitlines() if line.strip().startswith("RCOU "))
    assert rcou >= 0.99 * clean.messages["RCOU"][0], (rcou, clean.messages["RCOU"])
    assert f"duration    {clean.duration:.1f} s" in out
    assert f.meta.segment == pytest.approx((clean.segments[0][0], clean.segments[0][1]), abs=0.5)
    d = f.meta.extra["damage"]
    assert 1000 <= d["damaged_bytes"] <= 10_000 and d["damaged_spans"] >= 10
    assert mid - 60_000 < d["first_damage_offset"] < mid + 50_000
    assert any("damaged data" in n for n in f.meta.notes)
    assert f"PROBLEM: damaged data: {d['damaged_bytes']:,} byte(s) in {d['damaged_spans']} span(s)" in out


def _ulog_data_offsets(data: bytes, topic: str) -> list[int]:
    """Offsets of the payload (after msg_id) of every data message of ``topic`` in an undamaged ULog."""
    from quadflow.sources.ulog import ULogScanner

    sc = ULogScanner()
    pos, ids, out = 16, {}, []
    while pos + 3 <= len(data):
        ln, typ = struct.unpack_from("<HB", data, pos)
        if typ == ord("A"):
            ids[struct.unpack_from("<H", data, pos + 4)[0]] = data[pos + 6:pos + 3 + ln].decode()
        elif typ == ord("D") and ids.get(struct.unpack_from("<H", data, pos + 3)[0]) == topic:
            out.append(pos + 5)
        end = sc._check(data, pos, True)
        assert isinstance(end, int), (pos, end)
        pos = end
    return out


def test_ulog_with_flipped_timestamp_bytes_keeps_a_sane_clock(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture) -> None:
    src = _need(LOGS / "esc_status_log.ulg")
    data = bytearray(src.read_bytes())
    offs = _ulog_data_offsets(bytes(data), "vehicle_attitude")
    assert len(offs) > 100
    data[offs[len(offs) // 2] + 5] ^= 0x40   # one timestamp ~ 7e10 s into the future
    data[offs[len(offs) // 3] + 3] ^= 0x10   # one ~ 68 s in the past
    data[offs[-1] + 6] ^= 0x10               # the last one far ahead (it is the log's last timestamp)
    p = tmp_path / "clock.ulg"
    p.write_bytes(bytes(_flip(bytes(data), 200, len(data) // 3, 2 * len(data) // 3, seed=3)))
    clean = inspect_log(src)
    info = inspect_log(p)
    assert info.duration == pytest.approx(clean.duration, abs=1.0), info.duration
    assert any("damaged timestamps" in pr and "vehicle_attitude" in pr for pr in info.problems), info.problems
    assert any(pr.startswith("damaged data") for pr in info.problems)
    (f,) = read_log(p)
    assert f.duration == pytest.approx(_clean(src)[0][0].duration, abs=1.0)
    assert main(["info", str(p)]) == 0
    assert "damaged timestamps" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["16.BIN", "mav.tlog", "esc_status_log.ulg"])
def test_zero_tail_stops_at_the_valid_data(name: str, tmp_path: Path) -> None:
    src = _need(LOGS / name)
    clean, t_clean = _clean(src)
    p = tmp_path / f"zeros_{name}"
    with open(p, "wb") as fh:
        fh.write(src.read_bytes())
        fh.write(bytes(8 << 20))  # 8 MB of zeros: pymavlink/pyulog alone take ~3 s per MB
    t0 = time.perf_counter()
    back = read_log(p)
    dt = time.perf_counter() - t0
    assert dt < 3.0 * t_clean + 2.0, (dt, t_clean)
    assert len(back) == len(clean)
    for a, b in zip(back, clean):
        assert a.meta.segment == b.meta.segment
        np.testing.assert_array_equal(a.U, b.U)
        np.testing.assert_array_equal(a.S, b.S)
    assert any("zeros" in n and "not read" in n for n in back[0].meta.notes)


def test_huge_sparse_zero_tail_is_not_read(tmp_path: Path) -> None:
    """A 4 GB tail (a sparse file: no disk used) costs no more than a few MB."""
    src = _need(SAMPLES / "sample_px4.ulg")
    p = tmp_path / "huge.ulg"
    p.write_bytes(src.read_bytes())
    try:
        os.truncate(p, p.stat().st_size + (4 << 30))
    except OSError:
        pytest.skip("cannot make a sparse file here")
    t0 = time.perf_counter()
    info = inspect_log(p)
    assert time.perf_counter() - t0 < 10.0
    assert any("4,294,967,296 byte(s) of zeros" in n for n in info.notes), info.notes
    assert info.duration == pytest.approx(inspect_log(src).duration, abs=1e-6)


# ---------------------------------------------------------------------------------------------------- truncated
def test_log_cut_at_10_percent_has_no_flight(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for name in ("log171.bin", "16.BIN"):
        data = _need(LOGS / name).read_bytes()
        p = tmp_path / f"cut10_{name}"
        p.write_bytes(data[: len(data) // 10])
        with pytest.raises(LogReadError, match="no airborne segment") as ei:
            read_log(p)
        msg = str(ei.value)
        assert p.name in msg and "ends inside a record" in msg
        assert main(["identify", str(p), "--methods", "lsq", "--no-figures", "-o", str(tmp_path / "r")]) == 1
        assert p.name in capsys.readouterr().err and not (tmp_path / "r").exists()
        info = inspect_log(p)
        assert not info.segments and any("no airborne segment" in pr for pr in info.problems)


@pytest.mark.parametrize("name", ["log171.bin", "esc_status_log.ulg"])
def test_log_cut_at_50_percent_is_reported_truncated(name: str, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    data = _need(LOGS / name).read_bytes()
    p = tmp_path / f"cut50_{name}"
    p.write_bytes(data[: len(data) // 2])
    assert main(["info", str(p)]) == 0
    assert "PROBLEM: the file is truncated" in capsys.readouterr().out
    flights = read_log(p)
    last = flights[-1]
    assert last.meta.extra["airborne"]["truncated"] and last.meta.extra["airborne"]["ends_in_flight"]
    assert any("truncated" in n for n in last.meta.notes)
    for f in flights:  # never a ground-only segment: the vehicle moves and the motors hold lift thrust
        phi, theta = f.states["phi"].to_numpy(), f.states["theta"].to_numpy()
        assert max(np.ptp(phi), np.ptp(theta)) > math.radians(2.0)
        hover = f.meta.extra["airborne"]["run_hover_thrust"]
        assert f.meta.extra["hover"]["thrust_fraction_mean"] > 0.6 * hover


# ---------------------------------------------------------------------------------------------------- airborne
_FMT = """FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format,Columns
FMT, 129, 23, PARM, QNf, TimeUS,Name,Value
FMT, 130, 40, ATT, QffffffHH, TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw
FMT, 131, 40, RCOU, QHHHHHHHHHHHHHH, TimeUS,C1,C2,C3,C4,C5,C6,C7,C8,C9,C10,C11,C12,C13,C14
FMT, 132, 40, XKF1, QffffffffffffffB, TimeUS,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH,C
FMT, 133, 5, EV, QB, TimeUS,Id
FMT, 134, 60, MSG, QZ, TimeUS,Message
"""
_PARAMS = {"FRAME_CLASS": 1, "FRAME_TYPE": 1, "MOT_PWM_MIN": 1000, "MOT_PWM_MAX": 2000, "MOT_SPIN_MIN": 0.15,
           "MOT_SPIN_MAX": 0.95, "MOT_THST_EXPO": 0.5, "MOT_THST_HOVER": 0.4}


def _ground_then_flight_log(path: Path, *, takeoff: float | None = 14.0, landing: float = 40.0,
                            zero_position_until: float = -1.0, seed: int = 0) -> Path:
    """A 10 Hz DataFlash text log: armed at 1 s; motors under attitude-controller wind-up at 10 % thrust (a quarter
    of hover, above idle) from 2 s,
    a ramp to hover thrust (0.4) over 10-14 s with the attitude frozen (on the ground); take-off at ``takeoff``
    (climb at 0.5 m/s, roll/pitch oscillating by a few degrees), landing at ``landing`` (at rest from then, at a
    new rest attitude), motors at hover thrust 1 s more, then idle, disarmed at 46 s. ``takeoff=None``: the
    vehicle never moves (tied down). Position and velocity are exactly 0 before ``zero_position_until``."""
    from quadflow.writers import ardupilot_pwm_from_u

    rng = np.random.default_rng(seed)
    lines = [_FMT.strip()] + [f"PARM, 1000, {k}, {v}" for k, v in _PARAMS.items()]
    lines += ["MSG, 1000, ArduCopter V4.0.0 (test)", "EV, 1000000, 10"]
    up = takeoff if takeoff is not None else math.inf
    for k in range(int(47 * 10)):
        t = 0.5 + k / 10
        tu = int(round(t * 1e6))
        if t < 2.0 or t > 43.0:
            thrust = 0.0
        elif t < 10.0:
            thrust = 0.1
        elif t < 14.0:
            thrust = 0.1 + (0.4 - 0.1) * (t - 10.0) / 4.0
        elif t < landing + 1.0:
            thrust = 0.4 + (0.02 * math.sin(3.0 * t) if up <= t <= landing else 0.0)
        else:
            thrust = 0.03
        flying = up <= t <= landing
        if flying:
            roll = 3.0 * math.sin(1.3 * (t - up)) + 1.5 * math.sin(4.1 * (t - up))
            pitch = -0.5 + 2.5 * math.sin(0.9 * (t - up))
            alt = min(0.5 * (t - up), 5.0) - max(0.0, (t - (landing - 10.0)) * 0.5)
            alt = max(alt, 0.0)
            vd = -0.5 if t - up < 10.0 else (0.5 if t > landing - 10.0 else 0.0)
        else:
            roll, pitch = (0.3, -0.5) if t < up else (0.1, -0.4)
            alt, vd = 0.0, 0.0
        roll += rng.normal(0.0, 0.02)
        pitch += rng.normal(0.0, 0.02)
        pn, pe, pd = (0.0, 0.0, 0.0) if t < zero_position_until else (1.0 + 0.1 * t, 2.0, -alt)
        vn, ve = (0.0, 0.0) if t < zero_position_until else (0.1, 0.0)
        vd = 0.0 if t < zero_position_until else vd
        lines.append(f"ATT, {tu}, 0, {roll:.4f}, 0, {pitch:.4f}, 0, 10.0, 0, 0")
        lines.append(f"XKF1, {tu}, {roll:.4f}, {pitch:.4f}, 10, {vn}, {ve}, {vd}, 0, {pn:.4f}, {pe}, {pd:.4f}, 0, 0, "
                     "0, 0, 0")
        pwm = int(ardupilot_pwm_from_u(np.array([math.sqrt(thrust)]), _PARAMS)[0]) if thrust > 0 else 1000
        lines.append(f"RCOU, {tu}, {pwm}, {pwm}, {pwm}, {pwm}, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0")
    lines.append("EV, 46000000, 11")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_takeoff_and_landing_come_from_motion_and_thrust(tmp_path: Path) -> None:
    """Wind-up on the ground (10 % thrust, 8 s) and a 4 s ramp with the attitude frozen are not flight: the
    segment starts at the take-off (14 s) and ends at the landing (40 s), not at the motor activity (2-43 s)."""
    p = _ground_then_flight_log(tmp_path / "windup.log")
    (f,) = read_log(p)
    a, b = f.meta.segment
    assert a == pytest.approx(14.0, abs=0.3) and b == pytest.approx(40.0, abs=0.5), (a, b)
    ab = f.meta.extra["airborne"]
    assert ab["ground_before_s"] == pytest.approx(12.0, abs=0.5) and ab["ground_after_s"] > 0.5
    assert not ab["starts_in_flight"] and not ab["ends_in_flight"] and not ab["truncated"]
    # the hover thrust the segment implies is that of the flight, not diluted by ground time
    assert f.meta.extra["hover"]["thrust_fraction_mean"] == pytest.approx(0.4, abs=0.01)
    notes = " ".join(f.meta.notes)
    assert "take-off at 14" in notes and "were on the ground" in notes
    info = inspect_log(p)
    assert len(info.segments) == 1 and info.segments[0][0] == pytest.approx(a, abs=1e-9)


def test_motors_at_hover_thrust_without_motion_are_not_a_flight(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture) -> None:
    p = _ground_then_flight_log(tmp_path / "tied_down.log", takeoff=None)
    with pytest.raises(LogReadError, match="did not move") as ei:
        read_log(p)
    assert "tied_down.log" in str(ei.value)
    assert main(["identify", str(p), "--methods", "lsq", "--no-figures", "-o", str(tmp_path / "r")]) == 1
    assert "tied_down.log" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------- validity
def test_ardupilot_position_stuck_at_zero_is_missing(tmp_path: Path) -> None:
    p = _ground_then_flight_log(tmp_path / "nogps.log", zero_position_until=20.0)
    (f,) = read_log(p)
    assert set(f.available_states()) == {"phi", "theta", "psi"}  # no RATE, no IMU: rates absent too
    assert {"x", "y", "z", "vx", "vy", "vz"}.isdisjoint(f.meta.noise)
    why = [n for n in f.meta.notes if n.startswith("states x/y missing")]
    assert why and "exactly 0" in why[0] and "6.0 s" in why[0], f.meta.notes
    assert any("missing" in n and "exactly 0" in n for n in inspect_log(p).notes)
    # valid from the start: positions kept
    (g,) = read_log(_ground_then_flight_log(tmp_path / "gps.log"))
    assert {"x", "y", "z"} <= set(g.available_states())


def _px4_flight(duration: float = 8.0) -> Flight:
    from quadflow.params import PX4_QUAD_X
    from quadflow.sources import cosim

    return cosim.fly("hover_steps", layout=PX4_QUAD_X, dt=0.02, duration=duration, noise={}, seed=1)


def test_px4_xy_valid_zero_is_not_a_position(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from quadflow.writers import write_ulog

    path = write_ulog(_px4_flight(), tmp_path / "deadreckoning.ulg")
    data = bytearray(path.read_bytes())
    offs = _ulog_data_offsets(bytes(data), "vehicle_local_position")
    assert len(offs) > 50
    for o in offs[len(offs) // 4: len(offs) // 2]:  # xy_valid (after timestamp, timestamp_sample) = 0
        assert data[o + 16] == 1
        data[o + 16] = 0
    bad = tmp_path / "xy_invalid.ulg"
    bad.write_bytes(bytes(data))
    (f,) = read_log(bad)
    assert {"x", "y"}.isdisjoint(f.available_states()) and {"z", "vx", "vy", "vz"} <= set(f.available_states())
    assert any(n.startswith("states x/y missing") and "xy_valid = 0" in n for n in f.meta.notes), f.meta.notes
    (g,) = read_log(path)
    assert {"x", "y"} <= set(g.available_states())
    assert main(["info", str(bad)]) == 0
    assert "states x/y missing" in capsys.readouterr().out


def test_px4_default_rotor_geometry_is_not_an_arm_length(tmp_path: Path) -> None:
    from quadflow.writers import write_ulog

    ca = {"CA_ROTOR_COUNT": 4}
    for i, (x, y, km) in enumerate([(1, 1, 0.05), (-1, -1, 0.05), (1, -1, -0.05), (-1, 1, -0.05)]):
        ca.update({f"CA_ROTOR{i}_PX": x, f"CA_ROTOR{i}_PY": y, f"CA_ROTOR{i}_KM": km})
    path = write_ulog(_px4_flight(6.0), tmp_path / "defaults.ulg", params=ca)
    info = inspect_log(path)
    text = format_info(info)
    assert "1.414" not in text and "normalised" in info.frame, info.frame
    (f,) = read_log(path)
    assert "rotor_radius_m" not in f.meta.extra and "normalised" in f.meta.extra["rotor_geometry"]
    # an airframe's own geometry (metres) is reported as such
    real = {**ca, **{f"CA_ROTOR{i}_P{a}": 0.15 * ca[f"CA_ROTOR{i}_P{a}"] for i in range(4) for a in "XY"}}
    info2 = inspect_log(write_ulog(_px4_flight(6.0), tmp_path / "airframe.ulg", params=real))
    assert "mean radius 0.212 m" in info2.frame


@pytest.mark.parametrize("writer", ["write_tlog", "write_dataflash", "write_ulog"])
def test_exact_zero_velocity_during_a_level_hover_is_not_invalid(tmp_path, writer):
    """An autopilot's smooth velocity estimate is exactly 0 while a vehicle hovers level; attitude noise (0.01 rad,
    yaw near the 0/360 deg wrap of DataFlash ATT) is not motion: vx, vy stay states."""
    from quadflow import writers
    from quadflow.params import ARDUPILOT_QUAD_X, PX4_QUAD_X
    from quadflow.pipeline import load_source
    from quadflow.sources.cosim import fly

    lay = PX4_QUAD_X if writer == "write_ulog" else ARDUPILOT_QUAD_X
    noise = {"x": 0.05, "y": 0.05, "z": 0.05, "phi": 0.01, "theta": 0.01, "psi": 0.01}
    f = fly("paper", duration=8.0, layout=lay, noise=noise, seed=1)
    assert np.all(f.states[["vx", "vy"]].to_numpy()[:100] == 0.0)  # the opening hover: exactly 0
    ext = {"write_tlog": ".tlog", "write_dataflash": ".bin", "write_ulog": ".ulg"}[writer]
    path = getattr(writers, writer)(f, tmp_path / f"hover{ext}", values="measured")
    (fl,) = load_source(path)
    assert {"vx", "vy", "vz"} <= set(fl.observed_channels())
    assert not any("exactly 0" in n for n in fl.meta.notes)


def test_damaged_dataflash_leaves_file_descriptor_2_silent(tmp_path: Path) -> None:
    """Reading does not redirect file descriptor 2 (no process-wide side effect): the byte scan hands pymavlink's
    compiled indexer only valid records, so nothing reaches C-level stderr even for a damaged log."""
    import subprocess
    import sys

    src = _need(LOGS / "16.BIN")
    data = src.read_bytes()
    mid = len(data) // 2
    p = tmp_path / "flipped.bin"
    p.write_bytes(_flip(data, 1000, mid - 50_000, mid + 50_000, seed=8))
    code = ("import sys; from quadflow.sources.logs import read_log; fl = read_log(sys.argv[1]); "
            "print(len(fl), sum('damaged' in n for n in fl[0].meta.notes))")
    res = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["1", "1"] or int(res.stdout.split()[1]) >= 1, res.stdout
    assert res.stderr == "", res.stderr[:2000]
