"""The comparison plot: lines over N, or one bar per policy where there is one N."""

import math

import pytest

from cw_marl.viz.compare_plot import Point, plot_points


def test_one_world_gets_a_bar_per_policy_with_its_return_and_fraction(tmp_path):
    pts = [Point(8, "optimal", 5.0, 0.1), Point(8, "whittle", 4.5, 0.1), Point(8, "random", 1.0, 0.05),
           Point(8, "dqn", math.nan, math.nan)]  # no number: no bar
    fig = plot_points(pts, ["optimal", "whittle", "random", "dqn"], 0.9, tmp_path / "one.png", "one world")
    assert (tmp_path / "one.png").stat().st_size > 0
    left, right = fig.axes
    widths = sorted(b.get_width() for b in left.patches)
    assert widths == pytest.approx([1.0, 4.5, 5.0])
    assert sorted(b.get_width() for b in right.patches) == pytest.approx([0.2, 0.9, 1.0])
    # the policies' order from the top, each bar at its policy's label
    at = {t.get_position()[1]: t.get_text() for t in left.get_yticklabels()}
    assert [at[y] for y in sorted(at, reverse=True)] == ["optimal", "whittle", "random"]
    assert {at[b.get_y() + b.get_height() / 2]: b.get_width() for b in left.patches} == \
        pytest.approx({"optimal": 5.0, "whittle": 4.5, "random": 1.0})


def test_several_worlds_get_a_line_per_policy(tmp_path):
    pts = [Point(n, name, v * n, 0.1) for n in (3, 4, 5) for name, v in (("a", 1.0), ("b", 0.9))]
    fig = plot_points(pts, ["a", "b"], 0.9, tmp_path / "many.png", "three worlds")
    left, _ = fig.axes
    assert not left.patches and len(left.lines) >= 2
