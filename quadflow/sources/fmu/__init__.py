"""The quadrotor FMU: build quadflow's own FMU from its packaged C sources and step any FMI 2.0 co-simulation FMU as a
plant.

* :func:`build_fmu` (:mod:`.build`) compiles ``quadrotor/src/quadrotor.c`` (package data) with fmpy's
  ``build_platform_binary`` and zips it with ``quadrotor/modelDescription.xml`` and the sources into
  ``quadflow_quadrotor.fmu`` (cached, rebuilt when a source changes, validated with ``fmpy.validate_fmu``).
* :class:`FmuPlant` (:mod:`.plant`) steps an FMU through fmpy's ``FMU2Slave`` with pre-built ctypes arrays (no
  per-step allocation besides the returned list): ``reset(s0, params, layout)``, ``step(u, dt) -> state``,
  ``close()``.
* :class:`FmuMapping` (:mod:`.mapping`; conventions and units: :mod:`.conventions`) says which FMU variables are
  the four inputs and the states (with scale, offset, unit, checked against the FMU's declared units, and frame),
  which adapter turns quadflow's commands into the FMU's inputs (rotor commands, rotor speeds, rotor
  thrusts, thrust and torques, or thrust and attitude set-points: :data:`INPUT_ADAPTERS`) and its outputs into the
  model's states (Euler angles of either order or a quaternion; body or Euler-angle rates; NED or z-up frames), and
  optionally which are the physical parameters, rotor layout and initial state. A mapping file (JSON) makes any
  quadrotor FMU usable; :meth:`FmuMapping.default` fits quadflow's own FMU; :data:`MAPPINGS_DIR` holds examples.

States are in the model convention (DESIGN.md section 2): ``[x y z vx vy vz phi theta psi w1 w2 w3]`` in m, m/s,
rad, rad/s; world frame z up, ZYX Euler angles, body rates in FLU. Commands ``u1..u4`` are normalised.
An FMU without a binary for this platform is compiled from its ``sources/`` with ``fmpy.build.build_platform_binary``.
"""


from .build import CMAKE_OPTIONS, DEFAULT_BUILD_DIR, FMU_SOURCE_DIR, MAPPINGS_DIR, MODEL_IDENTIFIER, build_fmu
from .conventions import EULER_ORDERS, FRAMES, INPUT_ADAPTERS, LAYOUT_PARAM_NAMES, MAPPABLE_PARAMS, SETPOINT_INPUT_KINDS
from .mapping import Const, FmuMapping, VarMap
from .plant import FmuPlant

__all__ = [
    "CMAKE_OPTIONS", "DEFAULT_BUILD_DIR", "EULER_ORDERS", "FMU_SOURCE_DIR", "FRAMES", "INPUT_ADAPTERS",
    "LAYOUT_PARAM_NAMES", "MAPPABLE_PARAMS", "MAPPINGS_DIR", "MODEL_IDENTIFIER", "SETPOINT_INPUT_KINDS", "Const",
    "FmuMapping", "FmuPlant", "VarMap", "build_fmu",
]
