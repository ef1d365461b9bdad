"""Sinks: write a Flight as real autopilot log files: MAVLink ``.tlog``, PX4 ULog ``.ulg``, ArduPilot DataFlash
``.bin``.

These writers let quadflow produce logs from its own co-simulation (``logs/``, ``logs/make_samples.py``) so that
the log readers and the batch pipeline have files whose truth is known. Each writer is the exact inverse of the
firmware's documented conventions, so a reader written against the firmware reads the Flight back:

Frames (DESIGN.md §7)
    The model's world frame is z-up (North-West-Up for a log) and its body frame Front-Left-Up. The logs get
    NED / FRD: positions and velocities ``(x, -y, -z)``, body rates ``(p, -q, -r)``, ZYX Euler angles
    ``(phi, -theta, -psi)``; yaw is wrapped to [-pi, pi) (ATT.Yaw to [0, 360) deg) as the autopilots log it.
    PX4 quaternions are scalar-first ``(w, x, y, z)`` and rotate FRD body vectors into NED.

Commands (the paper's normalised command ``u`` in [0, 1], thrust ``F = b u^2``, thrust fraction ``T = u^2``)
    ArduPilot (tlog, DataFlash): ``a`` solves ``(1 - e) a + e a^2 = T`` with ``e = MOT_THST_EXPO`` (ArduPilot's
    ``apply_thrust_curve_and_volt_scaling`` with ``lift_max = 1``, battery compensation disabled by
    ``MOT_BAT_VOLT_MAX = 0``), then ``actuator = MOT_SPIN_MIN + (MOT_SPIN_MAX - MOT_SPIN_MIN) a`` and
    ``PWM = MOT_PWM_MIN + (MOT_PWM_MAX - MOT_PWM_MIN) actuator`` rounded to whole microseconds
    (``output_to_pwm``). The default ``MOT_THST_EXPO = 1`` (ArduPilot wiki, Motor Thrust Scaling: 0 is a
    completely linear curve, 1.0 very curved) makes thrust quadratic in ``a``, so ``a = u`` exactly: the reader's
    normalisation
    ``a = ((PWM - PWM_MIN)/(PWM_MAX - PWM_MIN) - SPIN_MIN)/(SPIN_MAX - SPIN_MIN)`` gives ``u`` back whether or
    not it applies the thrust curve. With another expo only a reader that applies the curve (``u = sqrt(T)``)
    reads ``u`` back.
    PX4 (ULog): ``actuator_motors.control[i]`` is the *normalised thrust* (uORB ``actuator_motors.msg``: "1 means
    maximum positive thrust"), so it holds ``T = u^2``; the output driver turns it into a signal with the
    inverse of ``rel_thrust = f s^2 + (1 - f) s`` (``f = THR_MDL_FAC``, PX4 ``FunctionMotors::updateValues``),
    and ``actuator_outputs.output[i] = PWM_MAIN_MIN + (PWM_MAIN_MAX - PWM_MAIN_MIN) s`` (whole microseconds).
    The default ``THR_MDL_FAC = 1`` gives ``s = u``. A reader therefore gets ``u = sqrt(control)`` from
    ``actuator_motors`` and ``u = (PWM - MIN)/(MAX - MIN)`` from ``actuator_outputs``.

Motor numbering
    The Flight's rotor layout must be one the autopilot has: ArduPilot quad X (FRAME_CLASS 1, FRAME_TYPE 1) or
    quad + (FRAME_TYPE 0); PX4 quad X (SYS_AUTOSTART 4001). Layouts are compared by geometry and spin
    direction, not by name (``PX4_QUAD_X`` and ``ARDUPILOT_QUAD_X`` are the same vehicle). The paper's '+'
    (1 front, 2 left, 3 rear, 4 right) is ArduPilot's quad + with other motor numbers; with
    ``remap_motors=True`` the writer renumbers the motors (paper 1, 2, 3, 4 -> ArduPilot motors 3, 2, 4, 1) and
    the log then describes an ArduPilot quad + whose reader gives ``u`` in ArduPilot's numbering. Without it,
    or for a layout no permutation matches, the writer raises :class:`~quadflow.errors.ConfigError`.

IMU
    The gyro is the body rate. The accelerometer is the specific force in FRD: the world acceleration over
    ``[t_k, t_k+1)`` from the velocity difference (the mean under the held command, as a delta-velocity IMU
    reports it), plus g upwards, rotated into the body with the attitude at ``t_k`` (so -9.81 m/s^2 on z in
    hover). Rotation during the interval makes it differ from the instantaneous value by at most about
    ``|w| dt |f|``.

What is written is ``flight.states`` (``values="states"``, the truth of a simulation, standing in for the
autopilot's estimate) or, with ``values="measured"``, each state replaced by its measurement channel where the
Flight has one. Every state must be available. Inputs must be normalised commands in [0, 1]: a rotor-speed
Flight has no PWM equivalent (ConfigError). Every message is written at every sample of the Flight except
status messages (heartbeat, system status, land detector, battery), written once a second and at the last sample.

Quantisation (what a round trip through a reader loses)
    float32 fields (MAVLink ATTITUDE/LOCAL_POSITION_NED/HIGHRES_IMU, DataFlash 'f', every ULog float): relative
    6e-8. PWM in whole microseconds: u to 0.5 / ((PWM_MAX - PWM_MIN)(SPIN_MAX - SPIN_MIN)) = 6.25e-4 with the
    ArduPilot defaults, 5e-4 for PX4 actuator_outputs (PX4 actuator_motors is float32: ~1e-8). DataFlash
    ATT/XKF1 angles in centidegrees: 0.005 deg = 8.7e-5 rad; POS Lat/Lng 1e-7 deg (~1 cm). MAVLink RAW_IMU:
    1 mG (9.8e-3 m/s^2, standard g 9.80665) and 1 mrad/s. Times: whole microseconds (MAVLink time_boot_ms whole
    milliseconds; MAVLink time_usec of SERVO_OUTPUT_RAW is uint32 and wraps after 71.6 min since boot, as on
    the vehicle).

Files are built in memory and then written atomically (temporary file in the target folder, then
``os.replace``): a failed write leaves nothing behind. Output is deterministic (no wall clock): the same Flight
gives the same bytes. Every file says in its own text messages that quadflow wrote it from a simulation.
"""

from ..autopilots.ardupilot import ARDUPILOT_DEFAULTS, ardupilot_pwm_from_u
from ..autopilots.px4 import PX4_DEFAULTS, px4_pwm_from_u, px4_thrust_from_u
from .common import DEFAULT_BOOT_TIME_S, DEFAULT_EPOCH_S, euler_to_quaternion
from .dataflash import write_dataflash
from .tlog import write_tlog
from .ulog import write_ulog

__all__ = [
    "ARDUPILOT_DEFAULTS", "DEFAULT_BOOT_TIME_S", "DEFAULT_EPOCH_S", "PX4_DEFAULTS", "write_dataflash", "write_tlog",
    "write_ulog", "ardupilot_pwm_from_u", "px4_thrust_from_u", "px4_pwm_from_u", "euler_to_quaternion",
]

