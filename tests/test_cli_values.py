"""mtc-eval's and mtc-paint's settings read in the grammar of mtc-train's overrides (mtc.cli.values)."""

import math

import pytest

from mtc.cli.values import UsageError, check_flag, parse_value


@pytest.mark.parametrize("text, expected", [
    ("[0,1]", [0, 1]), ("4", 4), ("-1", -1), ("0.5", 0.5), ("1e-3", 0.001), ("true", True), ("False", False),
    ("null", None), ("None", "None"), ("abc", "abc"), ("[train,val]", ["train", "val"]), ("'1,2'", "1,2"),
])
def test_values_parse_as_hydra_overrides(text, expected):
    value = parse_value("eval.x", text)
    assert value == expected and type(value) is type(expected)


def test_nan_is_a_float_for_the_checks_to_refuse():
    assert math.isnan(parse_value("viz.score_threshold", "nan"))


@pytest.mark.parametrize("text, match", [
    ("[0,", r"eval.x=\[0,: cannot parse the value \(.+\)"),
    ("1,2", "eval.x=1,2: one value, not a sweep"),
    ("range(3)", r"eval.x=range\(3\): one value, not a sweep"),
])
def test_unusable_values_name_the_key(text, match):
    with pytest.raises(UsageError, match=match):
        parse_value("eval.x", text)


def test_flags_are_booleans_only():
    assert check_flag(True, "viz.ply") is True
    for value in ("maybe", 1, None):
        with pytest.raises(UsageError, match=f"viz.ply must be true or false, got {value!r}"):
            check_flag(value, "viz.ply")
