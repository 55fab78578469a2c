"""Shared fixtures: real image pairs and one real alignment model."""

from __future__ import annotations

import numpy as np
import pytest

import stitching

from .shared_data import real_image


@pytest.fixture(scope="session")
def carpark() -> tuple[np.ndarray, np.ndarray]:
    return real_image("pairs/carpark_a.jpg"), real_image("pairs/carpark_b.jpg")


@pytest.fixture(scope="session")
def carpark_model(carpark) -> stitching.AlignmentModel:
    return stitching.align(*carpark)
