"""The belief figure's animation: a frame every few steps, bad arguments refused, an interrupted run
keeps the old file; the shadows and the hidden pedestrians drawn are the visibility model's."""

import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from navsds.datasets.synthetic import SyntheticConfig, generate_scene
from navsds.evaluation import slot_figures
from navsds.evaluation.slot_figures import animate_slot_beliefs, plot_slot_beliefs
from navsds.models.visibility import LineOfSight, OcclusionPolygons


def _scene():
    """A 30-step synthetic scene with an ego and parked cars."""
    return generate_scene(0, 0, SyntheticConfig(steps=30))


def _frames(path) -> list[np.ndarray]:
    """Every frame of the GIF at ``path`` as RGB [H, W, 3]."""
    with Image.open(path) as im:
        assert im.format == "GIF"
        frames = []
        for i in range(im.n_frames):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB")))
    return frames


def _beliefs(steps: int) -> SimpleNamespace:
    """Two slots by the kerb, P(I) rising from 0 to 1 (what the figure reads of a SlotFilterOutput)."""
    p = np.linspace(0.0, 1.0, steps)
    return SimpleNamespace(
        p_exists=np.stack([p, 1 - p], -1),
        mean=np.broadcast_to([[12.0, -6.5], [16.0, -7.0]], (steps, 2, 2)),
        cov=np.broadcast_to(0.5 * np.eye(2), (steps, 2, 2, 2)),
        slot_valid=np.ones((steps, 2), bool),
    )


@pytest.mark.parametrize("every, count", [(4, 8), (30, 1)])
def test_animation_has_a_frame_every_few_steps(tmp_path, every, count):
    path = animate_slot_beliefs(_scene(), _beliefs(30), tmp_path / "beliefs.gif", every=every, fps=5)
    frames = _frames(path)
    assert len(frames) == count  # ceil(30 / every): steps 0, every, 2 every, ...
    assert all((a != b).any() for a, b in itertools.pairwise(frames))  # the ego moves, t ticks
    with Image.open(path) as im:
        assert im.info["duration"] == 200  # ms at 5 fps


@pytest.mark.parametrize(
    "kwargs, name",
    [({"every": 0}, "every"), ({"every": 1.5}, "every"), ({"fps": 0}, "fps"), ({"fps": math.inf}, "fps")],
)
def test_animation_rejects_a_bad_every_or_fps(tmp_path, kwargs, name):
    with pytest.raises(ValueError, match=name):
        animate_slot_beliefs(_scene(), _beliefs(30), tmp_path / "beliefs.gif", **kwargs)
    assert not list(tmp_path.iterdir())


def test_an_interrupted_animation_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "beliefs.gif"
    path.write_bytes(b"old")
    calls = []

    def interrupted(*args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return draw(*args)

    draw = slot_figures._draw_beliefs_step
    monkeypatch.setattr(slot_figures, "_draw_beliefs_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        animate_slot_beliefs(_scene(), _beliefs(30), path)
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["beliefs.gif"]


def test_the_figure_draws_what_its_visibility_hides(tmp_path):
    scene, beliefs = _scene(), _beliefs(30)
    views = {name: slot_figures._BeliefView.of(scene, beliefs, vis)
             for name, vis in (("polygons", OcclusionPolygons()), ("los", LineOfSight()))}
    for t in (0, 15, 29):
        hidden = {name: view.pedestrians(t)[1] for name, view in views.items()}
        regions = {name: view.geometry(t)[0] for name, view in views.items()}
        # line of sight's shadows have no end: it hides the polygons' hidden pedestrians and more here
        assert np.all(hidden["los"] >= hidden["polygons"])
        # its regions (where the slots are placed) are the polygons, drawn as closed rings
        assert len(regions["los"]) == len(regions["polygons"]) > 0
        for ring in regions["los"]:
            np.testing.assert_array_equal(ring[0], ring[-1])
    assert sum(int(views["los"].pedestrians(t)[1].sum()) for t in range(30)) > sum(
        int(views["polygons"].pedestrians(t)[1].sum()) for t in range(30))
    path = plot_slot_beliefs(scene, beliefs, tmp_path / "los.png", visibility=LineOfSight())
    assert Image.open(path).format == "PNG"
