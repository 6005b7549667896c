"""Focus steps: which frames of a ramp are averaged and estimated once (service.steps)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import pytest

from service.steps import STEP_DECIMALS, focus_steps, step_parts


def _groups(
    focus: Sequence[float | None], files: list[int], shape: tuple[int, int] = (8, 8)
) -> list:
    return [g.tolist() for g in focus_steps(focus, files, [shape] * len(focus))]


def test_one_cube_of_three_steps_is_three_steps() -> None:
    focus = [-100.0] * 4 + [0.0] * 4 + [100.0] * 4
    assert _groups(focus, [0] * 12) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]


def test_a_step_spanning_two_files_is_one_step() -> None:
    # the recorder cuts cubes by frame count: file 0 ends inside the 50 nm step
    focus = [-50.0] * 4 + [50.0] * 2 + [50.0] * 2 + [150.0] * 4
    files = [0] * 6 + [1] * 6
    assert _groups(focus, files) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]


def test_one_file_per_step_gives_the_files_in_order() -> None:
    focus = [300.0] * 3 + [-300.0] * 3 + [0.0] * 3
    assert _groups(focus, [0, 0, 0, 1, 1, 1, 2, 2, 2]) == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]


def test_unknown_focus_is_one_step_per_file() -> None:
    focus: list[float | None] = [None] * 3 + [math.nan] * 2 + [None, 20.0, 20.0]
    files = [0, 0, 0, 1, 1, 2, 2, 2]
    assert _groups(focus, files) == [[0, 1, 2], [3, 4], [5], [6, 7]]


def test_labels_a_rounding_apart_are_one_step_other_shapes_and_scopes_are_not() -> None:
    tiny = 10.0**-STEP_DECIMALS / 10
    assert _groups([-tiny, 0.0, tiny, 1.0], [0, 0, 1, 1]) == [[0, 1, 2], [3]]
    shapes = [(8, 8), (8, 8), (6, 6)]
    assert [g.tolist() for g in focus_steps([5.0] * 3, [0, 1, 2], shapes)] == [[0, 1], [2]]
    scoped = focus_steps([5.0] * 4, [0, 1, 2, 3], [(8, 8)] * 4, scope=["a", "a", "b", "a"])
    assert [g.tolist() for g in scoped] == [[0, 1], [2], [3]]
    # a rounding boundary does not split two labels a float step apart
    assert _groups([12.3455, float(np.nextafter(12.3455, 0.0))], [0, 0]) == [[0, 1]]
    # and labels two rounding units apart are two steps
    step = 10.0**-STEP_DECIMALS
    assert _groups([101.0, 101.0 + 2 * step], [0, 0]) == [[0], [1]]


def test_a_revisited_focus_is_a_new_step() -> None:
    assert _groups([0.0, 0.0, 100.0, 100.0, 0.0, 0.0], [0, 0, 1, 1, 2, 2]) == [
        [0, 1], [2, 3], [4, 5]
    ]  # fmt: skip


def test_continuous_labels_never_merge_exposures() -> None:
    # a data set: every exposure its own focus; some agree to 1e-3 nm by chance
    rng = np.random.default_rng(1)
    focus = np.round(rng.uniform(-1100.0, 1100.0, 44000), 2).tolist()
    files = np.repeat(np.arange(440), 100).tolist()
    assert len(set(focus)) < len(focus)  # grouping by value alone would merge these
    steps = focus_steps(focus, files, [(8, 8)] * len(focus))
    adjacent_equal = sum(a == b for a, b in itertools.pairwise(focus))
    assert len(steps) == len(focus) - adjacent_equal


def test_every_frame_in_exactly_one_step_and_lengths_checked() -> None:
    rng = np.random.default_rng(0)
    focus = rng.choice([-1.0, 0.0, 1.0, math.nan], 50).tolist()
    files = np.repeat(np.arange(5), 10).tolist()
    steps = focus_steps(focus, files, [(4, 4)] * 50)
    assert sorted(np.concatenate(steps).tolist()) == list(range(50))
    with pytest.raises(ValueError, match="one entry per frame"):
        focus_steps([1.0, 2.0], [0], [(4, 4)] * 2)


def test_step_parts_say_which_files_hold_a_step() -> None:
    # files of 3, 2 and 4 frames; a step from the last frame of file 0 into file 2
    held = step_parts([3, 2, 4], np.array([2, 3, 4, 5]))
    assert [(k, i.tolist()) for k, i in held] == [(0, [2]), (1, [0, 1]), (2, [0])]
    assert [(k, i.tolist()) for k, i in step_parts([3], np.array([0, 1]))] == [(0, [0, 1])]
