"""Mutation probe (session 6): the sim_bench bounds are inclusive or exclusive as documented."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from sim_bench.arguments import resolve_camera, resolve_scenario
from sim_bench.planning import DatasetError
from sim_bench.scenarios import (
    MAX_DIVERSITY_NM,
    MAX_MAGNITUDE,
    MIN_MAGNITUDE,
    CameraConfig,
    ScenarioConfig,
    scenario,
)

S1 = scenario("S1")


@pytest.mark.parametrize("magnitude", [MIN_MAGNITUDE, MAX_MAGNITUDE])
def test_the_magnitude_bounds_are_inclusive(magnitude: float) -> None:
    """``0..30`` (the docstring): both ends are stars the simulator renders."""
    cam = CameraConfig.model_validate({**S1.camera.model_dump(), "magnitude": magnitude})
    assert cam.magnitude == magnitude
    assert resolve_camera(S1.camera, magnitude=magnitude, sampling=None).magnitude == magnitude


def test_the_cameras_largest_diversity_is_allowed() -> None:
    """``0..MAX_DIVERSITY_NM`` (1000), the same bound as a drawn range's ``hi``."""
    assert MAX_DIVERSITY_NM == 1000.0  # the figure the help and the docstrings give
    cam = CameraConfig.model_validate({**S1.camera.model_dump(), "diversity_nm": MAX_DIVERSITY_NM})
    assert cam.diversity_nm == MAX_DIVERSITY_NM


def test_a_sodium_range_of_one_altitude_is_refused() -> None:
    """``lo < hi``: an empty range draws every exposure at one altitude (no focus spread)."""
    with pytest.raises(ValidationError) as info:
        ScenarioConfig.model_validate({**S1.model_dump(), "sodium_range_m": (90e3, 90e3)})
    assert info.value.errors()[0]["loc"] == ("sodium_range_m",)
    with pytest.raises(DatasetError, match=r"^--sodium-range-km: .*lo < hi"):
        resolve_scenario("S1", sodium_range_km=(90.0, 90.0))
