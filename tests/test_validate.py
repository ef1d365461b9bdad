"""The shared number validator and JSON sanitiser (quadflow._validate)."""

from __future__ import annotations

import enum
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from quadflow._validate import check_number, is_number, json_safe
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
