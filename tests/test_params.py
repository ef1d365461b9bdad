"""Parameters, layouts, identifiable groups."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadflow.errors import ConfigError
from quadflow.params import (
    ARDUPILOT_QUAD_X,
    PX4_QUAD_X,
    TABLE1,
    QuadParams,
    RotorLayout,
    get_layout,
    groups_from_params,
    groups_jacobian,
)


def test_table1_values():
    p = QuadParams.paper_table1()
    assert (p.m, p.d, p.Jx, p.Jy, p.Jz, p.b, p.k) == (0.65, 0.165, 0.03, 0.025, 0.045, 3.50, 0.06)


def test_vector_roundtrip_and_order():
    v = TABLE1.to_vector()
    assert v.tolist() == [0.65, 0.165, 0.03, 0.025, 0.045, 3.5, 0.06]
    assert QuadParams.from_vector(v) == TABLE1


def test_misspelt_key_is_an_error():
    with pytest.raises(ConfigError, match="c_Dx"):
        QuadParams.from_dict({**TABLE1.as_dict(), "c_Dx": 0.1})
    with pytest.raises(ConfigError, match="missing"):
        QuadParams.from_dict({"m": 1.0})
    with pytest.raises(ConfigError, match="Jxx"):
        TABLE1.replace(Jxx=1.0)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, "abc"])
def test_nonpositive_or_nonfinite_rejected(bad):
    with pytest.raises(ConfigError, match="m"):
        TABLE1.replace(m=bad)


def test_groups_values():
    g = TABLE1.groups()
    np.testing.assert_allclose(g, [3.5 / 0.65, 0.165 * 3.5 / 0.03, 0.165 * 3.5 / 0.025, 0.06 / 0.045, 0.045 / 0.03])


def test_groups_jacobian_matches_finite_differences():
    p = TABLE1.to_vector()
    J = groups_jacobian(p)
    h = 1e-7
    Jn = np.column_stack([(groups_from_params(p + h * e) - groups_from_params(p - h * e)) / (2 * h) for e in np.eye(7)])
    np.testing.assert_allclose(J, Jn, rtol=1e-6, atol=1e-6)


def test_x_presets_agree_and_levers():
    """PX4 4001 and ArduPilot quad X share numbering (DESIGN §7); lever arms are d/sqrt(2); FLU: front-right y<0."""
    assert PX4_QUAD_X.xy == ARDUPILOT_QUAD_X.xy and PX4_QUAD_X.yaw_sign == ARDUPILOT_QUAD_X.yaw_sign
    x1, y1 = ARDUPILOT_QUAD_X.xy[0]
    assert x1 > 0 and y1 < 0 and math.hypot(x1, y1) == pytest.approx(1.0)
    M = ARDUPILOT_QUAD_X.mixer_matrix()
    assert np.linalg.matrix_rank(M) == 4
    np.testing.assert_allclose(np.abs(M[1:3]), 1 / math.sqrt(2))


def test_layout_validation_and_lookup():
    with pytest.raises(ConfigError, match="4 rotors"):
        RotorLayout("tri", ((1, 0), (0, 1), (-1, 0)), (1, -1, 1))
    with pytest.raises(ConfigError, match="yaw_sign"):
        RotorLayout("bad", ((1, 0), (0, 1), (-1, 0), (0, -1)), (1, 2, 1, -1))
    with pytest.raises(ConfigError, match="unknown rotor layout 'hexa'"):
        get_layout("hexa")
    lay = get_layout("plus")
    assert RotorLayout.from_dict(lay.to_dict()) == lay
