"""The shared number validator and JSON sanitiser (quadflow._validate)."""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd
import pytest

from quadflow._validate import Validated, check_number, is_number, json_safe
from quadflow.errors import ConfigError


def test_is_number_refuses_bools_and_accepts_numpy_scalars():
    assert is_number(1) and is_number(2.5) and is_number(np.float32(1)) and is_number(np.int64(3))
    assert not any(is_number(v) for v in (True, np.bool_(True), "1", None, [1], 1j))


@pytest.mark.parametrize("v,kw,ok", [
    (0.0, {"lo": 0.0}, True), (0.0, {"lo": 0.0, "lo_open": True}, False), (0.5, {"lo": 0, "hi": 0.5}, True),
    (0.50001, {"lo": 0, "hi": 0.5}, False), (math.nan, {}, False), (math.inf, {}, False),
    (math.inf, {"finite": False}, True), (math.nan, {"finite": False}, False), (3, {"integer": True}, True),
    (3.0, {"integer": True}, False), (True, {}, False), ("2", {}, False),
])
def test_check_number_bounds(v, kw, ok):
    if ok:
        assert check_number(v, "x", **kw) == v
    else:
        with pytest.raises(ConfigError, match=r"^x must be"):
            check_number(v, "x", **kw)


def test_check_number_message_names_field_range_unit_and_value():
    with pytest.raises(ConfigError) as e:
        check_number(-1.0, "horizon_s", lo=0.0, lo_open=True, unit="s")
    assert str(e.value) == "horizon_s must be a finite number > 0 [s], got -1.0"


def test_json_safe_gives_strict_json():
    class Colour(enum.Enum):
        RED = "red"

    doc = {1: np.float64(np.nan), "a": np.arange(3), "b": (np.int32(2), np.bool_(False), math.inf),
           "c": Colour.RED, "p": Path("/tmp/x"), "t": pd.DataFrame({"x": [1, 2]}), "s": {2, 1}, "o": object}
    out = json_safe(doc)
    json.dumps(out, allow_nan=False)
    assert out["1"] is None and out["a"] == [0, 1, 2] and out["b"] == [2, False, None]
    assert out["c"] == "red" and out["p"] == "/tmp/x" and out["t"] == "table(2, 1)" and out["s"] == [1, 2]
    short = json_safe({"big": np.zeros((100, 3)), "long": list(range(100))}, max_items=64)
    assert short == {"big": "array(100, 3)", "long": "list[100]"}


# ---------------------------------------------------------------- the configs' one validator

@dataclass(frozen=True)
class Demo(Validated):
    x: Any = 0.5
    n: Any = 3
    flag: Any = True
    mode: Any = "a"
    span: Any = (0.0, 1.0)
    lags: Any = (0.0,)
    opt: Any = None
    sig: Any = None

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "x": ("num", {"lo": 0.0, "hi": 1.0}, "a fraction"), "n": ("int", 1, 8), "flag": ("bool",),
        "mode": ("choice", ("a", "b", "c")), "span": ("pair", "decades"), "lags": ("numbers", {"lo": 0.0}),
        "opt": ("num?", {"lo": 0.0, "lo_open": True, "unit": "s"}), "sig": ("mapping?", ("x", "y"), "channel"),
    }


def test_check_fields_rules_messages_and_normalisation():
    d = Demo(n=np.int64(4), flag=np.bool_(False), span=[-1, 2], lags=[0, 0.01], sig={"x": 0.1})
    assert type(d.n) is int and d.flag is False and d.span == (-1.0, 2.0) and d.lags == (0.0, 0.01)
    assert d.sig == {"x": 0.1}
    bad = {
        "x": (1.5, "Demo.x must be a finite number within [0, 1], got 1.5 (a fraction)"),
        "n": (9, "Demo.n must be an integer within [1, 8], got 9"),
        "flag": (1, "Demo.flag must be True or False, got 1"),
        "mode": ("d", "Demo.mode must be 'a', 'b' or 'c', got 'd'"),
        "span": ((2.0, 1.0), "Demo.span must be (lo, hi) decades with lo <= hi, got (2.0, 1.0)"),
        "lags": ((0.0, -1.0), "Demo.lags[1] must be a finite number >= 0, got -1.0"),
        "opt": (0.0, "Demo.opt must be None or a finite number > 0 [s], got 0.0"),
        "sig": ({"x": -1.0}, "Demo.sig['x'] must be a finite number > 0, got -1.0"),
    }
    for name, (v, msg) in bad.items():
        with pytest.raises(ConfigError) as e:
            Demo(**{name: v})
        assert str(e.value) == msg, name
    for v in (True, math.nan, math.inf, "0.5", None):  # bools, NaN and inf are never numbers
        with pytest.raises(ConfigError, match=r"^Demo\.x must be"):
            Demo(x=v)
    with pytest.raises(ConfigError, match="non-empty sequence"):
        Demo(lags=())
    with pytest.raises(ConfigError, match="unknown channel name"):
        Demo(sig={"z": 1.0})


@pytest.mark.parametrize("make,field", [
    ("lsq", "window_coef"), ("lsq", "smooth_polyorder"), ("lsq", "free_run"), ("lsq", "kernel_halfwidth_rot_s"),
    ("rotation", "f_low"), ("rotation", "holdout"), ("rotation", "horizons"), ("rotation", "refine"),
    ("ekf", "q_vel"), ("ekf", "adapt_sweeps"), ("ekf", "smoother"), ("pinn", "gamma"), ("pinn", "hidden"),
    ("pinn", "scale"),
])
def test_every_config_refuses_bools_nan_and_names_class_field_and_value(make, field):
    """All four identifiers' configs go through the one validator: nonsense is refused with the class and field."""
    from quadflow.identify.ekf.config import EKFConfig
    from quadflow.identify.lsq import LSQConfig
    from quadflow.identify.pinn.config import PINNConfig
    from quadflow.identify.rotation.config import RotationConfig

    cls = {"lsq": LSQConfig, "rotation": RotationConfig, "ekf": EKFConfig, "pinn": PINNConfig}[make]
    for v in (math.nan, "1", [math.nan]):
        with pytest.raises(ConfigError) as e:
            cls(**{field: v})
        assert f"{cls.__name__}.{field}" in str(e.value) and "got" in str(e.value), str(e.value)
    default = getattr(cls(), field)
    if isinstance(default, bool):
        with pytest.raises(ConfigError, match="True or False"):
            cls(**{field: 1})
    else:
        with pytest.raises(ConfigError, match=f"{cls.__name__}.{field}"):
            cls(**{field: True})


def test_configs_keep_their_cross_field_rules():
    from quadflow.identify.lsq import LSQConfig
    from quadflow.identify.rotation.config import RotationConfig

    with pytest.raises(ConfigError, match="h_min_s < h_max_s"):
        LSQConfig(h_min_s=2.0, h_max_s=1.0)
    with pytest.raises(ConfigError, match="RotationConfig.f_high must be None or above f_low"):
        RotationConfig(f_low=5.0, f_high=2.0)
    with pytest.raises(ConfigError, match="RotationConfig.instruments"):
        RotationConfig(instruments="stream:")
    assert RotationConfig(instruments="stream:SIDD", lags=[0, 0.01]).lags == (0.0, 0.01)
    assert LSQConfig(hac_factor=np.int64(3)).hac_factor == 3
