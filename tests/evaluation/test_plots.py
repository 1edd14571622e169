"""Figures are written as PNG files a person can open."""

from typing import NamedTuple

import matplotlib.image as mpimg
import numpy as np
import pytest

from navsds.datasets.synthetic import generate_scene
from navsds.evaluation.experiments.occlusion_benchmark import default_model
from navsds.evaluation.plots import plot_occlusion, plot_slot_existence
from navsds.models.scene import scene_inputs


def test_occlusion_figure_is_a_png_with_content(tmp_path):
    path = plot_occlusion(generate_scene(0), 20, tmp_path / "scene0_step20.png")
    image = mpimg.imread(path)
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200
    assert image[..., :3].std() > 0.05  # not a blank canvas


def test_occlusion_figure_refuses_a_step_outside_the_scene(tmp_path):
    with pytest.raises(ValueError, match="step 500 outside"):
        plot_occlusion(generate_scene(0), 500, tmp_path / "x.png")


class _Beliefs(NamedTuple):
    p_exists: np.ndarray
    slot_valid: np.ndarray


def test_slot_existence_figure_is_a_png_with_content(tmp_path):
    # one slot commits at step 43, one falls to empty, one is padding (never drawn)
    t = np.arange(91)
    p = np.stack([np.where(t >= 43, 1.0, 0.45), np.exp(-t / 10.0) * 0.48, np.zeros(91)], -1)
    valid = np.broadcast_to([True, True, False], (91, 3))
    path = plot_slot_existence(_Beliefs(p, valid), tmp_path / "existence.png", marks={"pedestrian 14": 43})
    image = mpimg.imread(path)
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 400
    assert image[..., :3].std() > 0.05


def test_reveal_steps_are_the_first_reports_of_the_hidden_pedestrians():
    # synthetic scene 0: pedestrian 14, hidden ahead of a parked car, steps out and is seen at step 43;
    # pedestrian 13 is first seen at step 82
    _, truth = scene_inputs(generate_scene(0, 0), default_model())
    reveals = truth.reveal_steps()
    assert reveals == {14: 43, 13: 82}
    for agent, step in reveals.items():
        row = int(np.flatnonzero(truth.pedestrian_index == agent)[0])
        assert truth.new[row] and np.flatnonzero(truth.visible[row])[0] == step
