"""LayoutOptions: validated once, equivalent to the keyword form, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from btd_qp import DeformationLayout, DeformationOperator, LayoutOptions, PiecewiseBezier
from btd_qp.exceptions import ConfigurationError, InvalidInputError


@pytest.fixture
def traj() -> PiecewiseBezier:
    return PiecewiseBezier.line([0.0, 0.0], [4.0, 1.0], 0.0, 4.0, k=4, degree=3)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"soft_weight": 5.0},
        {"continuity": "parametric", "fix_end_velocity": "end", "pin_start": True},
    ],
)
def test_options_object_equals_keywords(traj, rng, kwargs) -> None:
    times = np.array([0.7, 1.9, 3.2])
    v = rng.normal(size=(3, 2))
    by_kw = DeformationOperator(traj.breakpoints, times, 3, **kwargs)
    by_opt = DeformationOperator(traj.breakpoints, times, 3, options=LayoutOptions(**kwargs))
    assert by_kw.layout.options == by_opt.layout.options
    np.testing.assert_array_equal(by_kw.apply(v), by_opt.apply(v))


def test_misspelt_keyword_is_named_with_a_suggestion(traj) -> None:
    with pytest.raises(ConfigurationError, match=r"'pin_strat' .*did you mean 'pin_start'"):
        DeformationLayout(traj.breakpoints, [1.0], 3, pin_strat=True)  # type: ignore[call-arg]
    with pytest.raises(ConfigurationError, match="did you mean 'soft_weight'"):
        DeformationOperator(traj.breakpoints, [1.0], 3, soft_wieght=1.0)  # type: ignore[call-arg]


def test_options_and_keywords_together_are_refused(traj) -> None:
    with pytest.raises(ConfigurationError, match="not both"):
        DeformationLayout(traj.breakpoints, [1.0], 3, options=LayoutOptions(), pin_start=True)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"continuity": "spatial"}, InvalidInputError, "continuity"),
        ({"fix_end_velocity": "middle"}, InvalidInputError, "fix_end_velocity"),
        ({"pin_start": "yes"}, InvalidInputError, "pin_start"),
        ({"pin_end": 1.0}, InvalidInputError, "pin_end"),
        ({"hold_start": -1}, InvalidInputError, "hold_start"),
        ({"hold_start": 1.5}, InvalidInputError, "hold_start"),
        ({"target_weights": -1.0}, InvalidInputError, "target_weights"),
        ({"target_weights": np.nan}, InvalidInputError, "target_weights"),
        ({"target_weights": "heavy"}, InvalidInputError, "target_weights"),
        ({"soft_weight": 0.0}, InvalidInputError, "soft_weight"),
        ({"soft_weight": np.inf}, InvalidInputError, "soft_weight"),
        ({"soft_weight": 1.0, "target_weights": 2.0}, ConfigurationError, "not both"),
        ({"pin_start": True, "hold_start": 0}, ConfigurationError, "pin_start"),
        ({"smoothness": {2: -1.0}}, InvalidInputError, "smoothness weight"),
        ({"smoothness": {-1: 1.0}}, InvalidInputError, "smoothness order"),
        ({"smoothness": 3.0}, InvalidInputError, "smoothness"),
        ({"extra_cost": np.ones((2, 3))}, InvalidInputError, "extra_cost"),
        ({"extra_cost": -np.ones((2, 3, 3))}, InvalidInputError, "semidefinite"),
        ({"extra_cost": np.triu(np.ones((3, 3)))[None]}, InvalidInputError, "symmetric"),
    ],
)
def test_bad_options_are_refused_at_construction(kwargs, error, match) -> None:
    with pytest.raises(error, match=match):
        LayoutOptions(**kwargs)


def test_normalisation_and_equality() -> None:
    a = LayoutOptions(fix_end_velocity=True, soft_weight=2.0, smoothness=[(2, 0.5), (2, 0.5)])
    b = LayoutOptions(fix_end_velocity="both", target_weights=2.0, smoothness={2: 1.0})
    assert a == b and hash(a) == hash(b)
    assert a.fix_end_velocity == "both" and a.smoothness == ((2, 1.0),)
    assert a != LayoutOptions()
    assert "smoothness" in repr(a) and "continuity" not in repr(a)
    with pytest.raises(AttributeError):
        a.pin_start = True  # type: ignore[misc]
    assert a.replace(pin_end=True).pin_end and not a.pin_end


def test_weights_of_the_wrong_length_are_an_input_error(traj) -> None:
    with pytest.raises(InvalidInputError, match="2 entries but there are 3 targets"):
        DeformationLayout(traj.breakpoints, [0.5, 1.5, 2.5], 3, target_weights=[1.0, 2.0])
