"""The residual Gaussian process: reproduces a smooth field, knows where it is unsure."""

from __future__ import annotations

import json

import numpy as np

from compensation.residual import ResidualModel
from config import load_config

# The shipped rig's input spans (H, L, θ): the GP's normalisation comes from the config.
INPUT_SCALE = np.array(load_config(environ={}).compensation.gp_input_scale.as_tuple())


def _field(sensors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A smooth known residual: a sag-like z term, a play-like x term, a small rotation."""
    h, translation, t = sensors.T
    reach = (translation + 440.0) / 880.0
    position = np.column_stack(
        [
            1.2 * np.sin(np.radians(2 * t)) * np.cos(np.pi * h / 400.0),
            0.3 * h / 400.0,
            -3.0 * reach**2 * np.cos(np.radians(t)),
        ]
    )
    rotation = np.column_stack([0.05 * reach, 0.02 * np.sin(np.radians(t)), np.zeros(len(h))])
    return position, rotation


def _sensors(n: int, seed: int, height_max: float = 400.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(0, height_max, n), rng.uniform(-440, 440, n), rng.uniform(-90, 90, n)]
    )


def test_reproduces_a_smooth_residual() -> None:
    train = _sensors(120, 0)
    dp, dr = _field(train)
    model = ResidualModel.fit(train, dp, dr, input_scale=INPUT_SCALE, restarts=1)
    test = _sensors(500, 1)
    tp, tr = _field(test)
    mp, mr, sp, sr = model.predict(test)
    assert np.sqrt(np.mean(np.sum((mp - tp) ** 2, axis=1))) < 0.1  # of a ~2 mm field
    assert np.sqrt(np.mean(np.sum((mr - tr) ** 2, axis=1))) < 0.005
    assert sp.shape == (500,)
    assert sr.shape == (500,)
    assert np.all(sp >= 0)


def test_std_grows_away_from_the_data() -> None:
    train = _sensors(80, 2, height_max=150.0)  # taught only low on the column
    dp, dr = _field(train)
    model = ResidualModel.fit(train, dp, dr, input_scale=INPUT_SCALE, restarts=1)
    near = _sensors(200, 3, height_max=150.0)
    far = near.copy()
    far[:, 0] = 400.0
    _, _, std_near, angle_near = model.predict(near)
    _, _, std_far, angle_far = model.predict(far)
    assert np.median(std_far) > 3 * np.median(std_near)
    assert np.median(angle_far) > 3 * np.median(angle_near)
    # On the data the uncertainty is about the noise-free fit: small.
    _, _, std_on, _ = model.predict(train)
    assert np.median(std_on) < np.median(std_near) + 1e-12


def test_round_trip_gives_equal_predictions() -> None:
    train = _sensors(40, 4)
    dp, dr = _field(train)
    dp = dp + np.random.default_rng(5).normal(0, 0.3, dp.shape)
    model = ResidualModel.fit(train, dp, dr, input_scale=INPUT_SCALE, restarts=2, seed=3)
    again = ResidualModel.from_parameters(json.loads(json.dumps(model.to_parameters())))
    test = _sensors(100, 6)
    for a, b in zip(model.predict(test), again.predict(test), strict=True):
        np.testing.assert_array_equal(a, b)


def test_without_an_orientation_group() -> None:
    train = _sensors(30, 7)
    dp, dr = _field(train)
    model = ResidualModel.fit(train, dp, dr, input_scale=INPUT_SCALE, restarts=1, rotation=False)
    _, rot, _, std = model.predict(_sensors(10, 8))
    assert np.all(rot == 0.0)
    assert np.all(np.isnan(std))
    again = ResidualModel.from_parameters(json.loads(json.dumps(model.to_parameters())))
    assert again.rotation is None
