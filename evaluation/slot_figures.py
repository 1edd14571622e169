"""The paper's belief figure: hidden-pedestrian slot beliefs over a scene, as panels (PNG) or every
step (GIF).

Per step: map lines, the visibility's regions now (filled) and at t = 0 (dashed: where the slots were
placed), vehicle boxes, observed (green) and hidden (red x) pedestrians, each valid slot's 2-sigma
ellipse with opacity ``P(I_m)``, and the ego. What is hidden and the regions come from the
visibility model the beliefs were filtered with (:class:`~navsds.models.visibility.Visibility`).
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgb, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from PIL import Image

from navsds.datasets.types import Scene
from navsds.evaluation.outputs import replacing
from navsds.models.sensor import scene_boxes
from navsds.models.visibility import OcclusionPolygons, Visibility, box_corners_numpy


def _ellipse(mean: np.ndarray, cov: np.ndarray, radius: float = 2.0, points: int = 48) -> np.ndarray:
    """[points, 2] the ``radius``-sigma ellipse of ``N(mean [2], cov [2, 2])``."""
    angle = np.linspace(0, 2 * np.pi, points)
    chol = np.linalg.cholesky(cov + 1e-12 * np.eye(2))
    return mean + radius * np.stack([np.cos(angle), np.sin(angle)], -1) @ chol.T


@functools.lru_cache(maxsize=8)
def _frame_geometry(visibility: Visibility):
    """A jitted ``(ego [2], boxes [V, 5], valid [V], points [P, 2]) -> (regions, hidden [P])`` of
    ``visibility``: one compile per scene (the shapes are the scene's), not one per frame."""

    def frame(ego: jax.Array, boxes: jax.Array, valid: jax.Array, points: jax.Array):
        occluders = visibility.occluders(boxes, valid)
        return visibility.regions(ego, occluders), visibility.hidden(visibility.field(ego, occluders), points)

    return jax.jit(frame)


@dataclass(frozen=True, eq=False)
class _BeliefView:
    """What every step of the belief figure draws from: the scene's boxes, the visibility and the
    filter's beliefs.

    Attributes:
        scene: the scene (it has an ego).
        boxes: [A, T, 5] every agent's box (x, y m; heading rad; length, width m); has_box [A, T].
        p_exists: [T, M] ``P(I_m)``; means [T, M, 2] m; covs [T, M, 2, 2] m^2; slot_valid [T, M].
        visibility: the visibility model the beliefs were filtered with.
    """

    scene: Scene
    boxes: np.ndarray
    has_box: np.ndarray
    p_exists: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    slot_valid: np.ndarray
    visibility: Visibility

    @classmethod
    def of(cls, scene: Scene, output: Any, visibility: Visibility) -> _BeliefView:
        """The view of ``scene`` and a SlotFilterOutput-like ``output`` (p_exists, mean, cov, slot_valid)."""
        if scene.tracks.ego_index is None:
            raise ValueError(f"scene {scene.id!r} has no ego track")
        beliefs = (np.asarray(getattr(output, k)) for k in ("p_exists", "mean", "cov", "slot_valid"))
        return cls(scene, *scene_boxes(scene), *beliefs, visibility)

    def geometry(self, t: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """At step ``t``: the visibility's regions (a closed ring [V + 1, 2] m each), and the positions
        [P, 2] m and hidden [P] bool of the pedestrians valid then."""
        tracks = self.scene.tracks
        occluder = self.has_box[:, t] & (tracks.categories == "vehicle")
        occluder[tracks.ego_index] = False
        pedestrians = tracks.categories == "pedestrian"
        regions, hidden = _frame_geometry(self.visibility)(
            self.ego(t), self.boxes[:, t], occluder, tracks.positions[pedestrians, t]
        )
        vertices = np.asarray(regions.vertices)[np.asarray(regions.valid)]
        rings = [np.concatenate([v, v[:1]]) for v in vertices]
        here = tracks.valid[pedestrians, t]
        return rings, tracks.positions[pedestrians, t][here], np.asarray(hidden)[here]

    @functools.cached_property
    def first(self) -> list[np.ndarray]:
        """The regions at t = 0 (where the slots' priors were placed)."""
        return self.geometry(0)[0]

    @property
    def num_steps(self) -> int:
        return self.p_exists.shape[0]

    def ego(self, t: int) -> np.ndarray:
        """[2] the ego's position at step ``t`` (m)."""
        tracks = self.scene.tracks
        return tracks.positions[tracks.ego_index, t]

    def vehicles(self, t: int) -> np.ndarray:
        """Indices of the occluders at step ``t``: the vehicles with a box, the ego excepted."""
        tracks = self.scene.tracks
        not_ego = np.arange(tracks.num_agents) != tracks.ego_index
        return np.flatnonzero((tracks.categories == "vehicle") & self.has_box[:, t] & not_ego)

    def pedestrians(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(positions [P, 2] m, hidden [P] bool) of the pedestrians valid at step ``t``."""
        _, pos, hidden = self.geometry(t)
        return pos, hidden

    def window(self, steps: Sequence[int], margin: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo [2], hi [2]) m: one window for every drawn step, so they compare at a glance: the ego's
        positions at ``steps`` and the pedestrians hidden at t = 0 (the t = 0 slots where none is), plus
        ``margin``."""
        pos, hidden = self.pedestrians(0)
        focus = pos[hidden] if hidden.any() else self.means[0][self.slot_valid[0]]
        anchor = np.concatenate([self.ego(np.asarray(steps)).reshape(-1, 2), focus])
        return anchor.min(0) - margin, anchor.max(0) + margin

    def p_text(self, t: int, top: int = 6) -> str:
        """The valid slots' ``P(I_m)`` at step ``t``, the ``top`` largest first, and their sum (the
        expected number of hidden pedestrians)."""
        valid = np.flatnonzero(self.slot_valid[t])
        p = self.p_exists[t, valid]
        order = np.argsort(-p, kind="stable")[:top]
        shown = "  ".join(f"m{valid[i]} {p[i]:.2f}" for i in order)
        rest = f"  (+{len(valid) - len(order)} lower)" if len(valid) > len(order) else ""
        return f"P(I_m), {len(valid)} valid slots: {shown}{rest}   sum {p.sum():.2f}"


#: The belief figure's colours, one per layer (the legend and the GIF palette read them too).
COLORS = {
    "map": "0.85",
    "shadow": "0.3",
    "first": "0.35",
    "vehicle": "tab:blue",
    "vehicle_edge": "navy",
    "observed": "tab:green",
    "hidden": "tab:red",
    "slot": "tab:orange",
    "ego": "black",
}


def _legend_handles() -> list[Artist]:
    """Proxy artists for the figure legend (drawn once, outside the axes, so it covers no data)."""
    slot_face = to_rgba(COLORS["slot"], 0.35)
    return [
        Line2D([], [], ls="none", marker="*", ms=12, color=COLORS["ego"], label="ego"),
        Patch(fc=COLORS["vehicle"], ec=COLORS["vehicle_edge"], alpha=0.8, label="vehicle"),
        Line2D([], [], ls="none", marker="o", color=COLORS["observed"], label="pedestrian, observed"),
        Line2D([], [], ls="none", marker="x", mew=2, color=COLORS["hidden"], label="pedestrian, hidden"),
        Patch(fc=COLORS["shadow"], alpha=0.18, label="occluded region now"),
        Line2D([], [], color=COLORS["first"], ls="--", lw=0.8, label="occluded region at t = 0"),
        Patch(fc=slot_face, ec=COLORS["slot"], label="slot belief (2σ, opacity = P(I))"),
    ]


def _draw_beliefs_step(ax: Axes, view: _BeliefView, t: int) -> list[Artist]:
    """Draw step ``t`` of the belief figure into ``ax`` (no limits, title or legend: the caller's):
    map lines, the visibility's regions now (filled) and at t = 0 (dashed), vehicle boxes, observed
    (green) and hidden (red x) pedestrians, each valid slot's 2-sigma ellipse with opacity
    ``P(I_m)``, and the ego. One collection per layer, so a frame is cheap to draw.

    Returns:
        the artists added (an animation removes them before drawing the next step).
    """
    veh, ego = view.vehicles(t), view.ego(t)
    now, pos, hidden = view.geometry(t)
    first = view.first
    slots = np.flatnonzero(view.slot_valid[t])
    alpha = np.clip(view.p_exists[t, slots], 0.02, 1.0)  # faint, not invisible, near P = 0
    edge = np.tile(to_rgba(COLORS["slot"]), (len(slots), 1))
    edge[:, 3] = alpha
    face = edge.copy()
    face[:, 3] = 0.35 * alpha
    ellipses = [_ellipse(view.means[t, m], view.covs[t, m]) for m in slots]
    layers = [
        LineCollection([f.points[:, :2] for f in view.scene.map_features], colors=COLORS["map"], lw=0.8, zorder=0),
        PolyCollection(now, facecolors=COLORS["shadow"], alpha=0.18, edgecolors="none", zorder=1),
        LineCollection(first, colors=COLORS["first"], linestyles="--", lw=0.8, zorder=1),
        PolyCollection(
            box_corners_numpy(view.boxes[veh, t]),
            facecolors=COLORS["vehicle"],
            edgecolors=COLORS["vehicle_edge"],
            alpha=0.8,
            zorder=2,
        ),
        PolyCollection(ellipses, facecolors=face, edgecolors=edge, lw=1.2, zorder=3),
    ]
    artists: list[Artist] = [ax.add_collection(c, autolim=False) for c in layers]
    artists += [
        ax.scatter(pos[~hidden, 0], pos[~hidden, 1], c=COLORS["observed"], s=30, zorder=4),
        ax.scatter(pos[hidden, 0], pos[hidden, 1], c=COLORS["hidden"], marker="x", s=45, zorder=4),
        ax.scatter([ego[0]], [ego[1]], c=COLORS["ego"], marker="*", s=200, zorder=5),
    ]
    return artists


def _frame_axes(ax: Axes, view: _BeliefView, t: int, window: tuple[np.ndarray, np.ndarray]) -> None:
    """The fixed window (m, equal aspect) and the title with the step and its time."""
    lo, hi = window
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_ylabel("y (m)")
    ax.set_title(f"t = {t} ({t * view.scene.tracks.dt:.1f} s)")


def plot_slot_beliefs(
    scene: Scene,
    output: Any,
    path: str | os.PathLike[str],
    steps: Sequence[int] = (0, 6, 24),
    visibility: Visibility | None = None,
    margin: float = 6.0,
) -> str:
    """The paper's belief figure: one panel per step of ``steps`` (clipped to the scene) with the
    visibility's regions now (filled) and at t = 0 (dashed), the ego, vehicle boxes, observed (green)
    and hidden (red x) pedestrians and each valid slot's 2-sigma ellipse, opacity = ``P(I_m)``; one
    window (metres) for all panels: the ego's positions and the pedestrians hidden at t = 0 plus
    ``margin``. The legend sits below the panels. :func:`animate_slot_beliefs` draws every step the
    same way.

    Args:
        output: a :class:`~navsds.inference.slot_filter.SlotFilterOutput` of ``scene`` (p_exists
            [T, M], mean [T, M, 2] m, cov [T, M, 2, 2] m^2, slot_valid [T, M]).
        visibility: the model's visibility (default ``OcclusionPolygons()``): what is drawn hidden.

    Returns:
        ``path`` (PNG), replaced whole.
    """
    view = _BeliefView.of(scene, output, OcclusionPolygons() if visibility is None else visibility)
    steps = [min(max(int(s), 0), view.num_steps - 1) for s in steps]
    window = view.window(steps, margin)
    w, h = window[1] - window[0]
    # panels as wide as the window's aspect asks at a fixed height (the window grows where a bound
    # cuts that): a wide window stacks them 3.2 in high, a tall one puts them side by side 4.5 in high
    if w >= 1.5 * h:
        shape, ax_h = (len(steps), 1), 3.2
        ax_w = float(np.clip(ax_h * w / h, 1.5 * ax_h, 12.0))
    else:
        shape, ax_h = (1, len(steps)), 4.5
        ax_w = float(np.clip(ax_h * w / h, 3.0, 1.5 * ax_h))
    window = _grown(window, ax_w / ax_h)
    fig, axes = plt.subplots(*shape, figsize=(shape[1] * ax_w + 0.8, shape[0] * ax_h + 0.8), squeeze=False)
    for ax, t in zip(axes.flat, steps, strict=True):
        _draw_beliefs_step(ax, view, t)
        _frame_axes(ax, view, t, window)
    for ax in axes[-1]:
        ax.set_xlabel("x (m)")
    fig.suptitle(scene.id)
    fig.tight_layout()
    fig.legend(handles=_legend_handles(), loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4, fontsize=8)
    with replacing(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return os.fspath(path)


class _GifWriter(PillowWriter):
    """:class:`~matplotlib.animation.PillowWriter` for a blitted figure, with one palette for every frame.

    - ``grab_frame`` reads the Agg canvas as the caller last drew it (:func:`animate_slot_beliefs`
      blits each step onto a background), where PillowWriter re-renders the whole figure per frame.
    - One palette: :data:`COLORS` exactly, the rest fitted to the first frame. PIL's default fits a
      palette per frame by pixel count, which turns the few red / green pedestrian pixels grey or orange.
    """

    def setup(self, fig: Figure, outfile: str | os.PathLike[str], dpi: float | None = None) -> None:
        super().setup(fig, outfile, dpi=dpi)
        self._quantized: list[Image.Image] = []
        self._palette: Image.Image | None = None

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        frame = Image.fromarray(np.asarray(self.fig.canvas.buffer_rgba())[..., :3])  # copies the canvas
        if self._palette is None:
            self._palette = _palette(frame)
        self._quantized.append(frame.quantize(palette=self._palette, dither=Image.Dither.NONE))

    def finish(self) -> None:
        if not self._quantized:  # failed before the first frame: nothing to write, let that error show
            return
        first, *rest = self._quantized
        first.save(self.outfile, save_all=True, append_images=rest, duration=round(1000 / self.fps), loop=0)


def _palette(frame: Image.Image, size: int = 256) -> Image.Image:
    """A ``P`` image holding a ``size``-colour palette: :data:`COLORS` and white, then ``frame``'s
    median-cut colours."""
    named = [tuple(round(255 * c) for c in to_rgb(v)) for v in (*COLORS.values(), "white")]
    fitted = frame.quantize(colors=size - len(named), method=Image.Quantize.MEDIANCUT).getpalette()
    colours = [c for rgb in named for c in rgb] + fitted[: 3 * (size - len(named))]
    palette = Image.new("P", (1, 1))
    palette.putpalette(colours + [0] * (3 * size - len(colours)))
    return palette


def animate_slot_beliefs(
    scene: Scene,
    output: Any,
    path: str | os.PathLike[str],
    visibility: Visibility | None = None,
    margin: float = 6.0,
    fps: float = 10,
    every: int = 1,
    dpi: int = 80,
) -> str:
    """The belief figure as a GIF: steps ``0, every, 2 every, ...`` (``ceil(T / every)`` frames) of
    ``scene``, each drawn as a panel of :func:`plot_slot_beliefs` is, in one fixed window (the ego's
    positions over those steps and the pedestrians hidden at t = 0, plus ``margin`` m, grown to the
    frame's aspect), titled with t and seconds, with the valid slots' ``P(I_m)`` (largest first and
    their sum) under the axes.

    Args:
        output: a :class:`~navsds.inference.slot_filter.SlotFilterOutput` of ``scene`` (as for
            :func:`plot_slot_beliefs`).
        visibility: as for :func:`plot_slot_beliefs`.
        path: the GIF to write (replaced whole: an interrupt leaves the old file or none).
        fps: frames per second of the GIF (> 0; GIF keeps a frame's time in hundredths of a second,
            so e.g. 30 plays at 33).
        every: draw every ``every``-th step (a positive integer).
        dpi: pixels per inch (the figure is 8.95 inches wide).

    Returns:
        ``path``.

    Raises:
        ValueError: ``every`` or ``fps`` out of range, or ``scene`` has no ego track.
    """
    if isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    if isinstance(fps, bool) or not isinstance(fps, int | float | np.number) or not 0 < fps < math.inf:
        raise ValueError(f"fps must be a positive finite number, got {fps!r}")
    view = _BeliefView.of(scene, output, OcclusionPolygons() if visibility is None else visibility)
    steps = range(0, view.num_steps, int(every))
    fig, ax, window = _animation_figure(view.window(steps, margin), dpi)
    fig.suptitle(scene.id, x=0.01, ha="left", fontsize=9)
    info = fig.text(0.01, 0.01, "", fontsize=7, family="monospace", va="bottom")
    handles = _legend_handles()
    fig.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 0.035), ncol=4, fontsize=7, frameon=False)
    _frame_axes(ax, view, 0, window)
    ax.set_xlabel("x (m)")
    ax.set_title(" ")  # the background has no title; each frame draws its own
    # blitting: the axes, ticks, legend and titles are rendered once; a frame restores them and draws
    # only the step's artists (a third of the time of a full render, which is mostly text)
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    writer = _GifWriter(fps=fps)
    drawn: list[Artist] = []
    with replacing(path) as tmp, writer.saving(fig, tmp, dpi):
        for t in steps:
            fig.canvas.restore_region(background)
            for artist in drawn:
                artist.remove()
            drawn = _draw_beliefs_step(ax, view, t)
            _frame_axes(ax, view, t, window)
            info.set_text(view.p_text(t))
            for artist in sorted(drawn, key=Artist.get_zorder):  # stable: the PNG's order within a zorder
                ax.draw_artist(artist)
            ax.draw_artist(ax.title)
            fig.draw_artist(info)
            writer.grab_frame()
    return os.fspath(path)


def _animation_figure(
    window: tuple[np.ndarray, np.ndarray],
    dpi: float,
    width: float = 8.0,
    heights: tuple[float, float] = (2.5, 8.0),
) -> tuple[Figure, Axes, tuple[np.ndarray, np.ndarray]]:
    """An Agg figure (no pyplot: blitting needs Agg whatever the backend) with one axes ``width``
    inches wide and as tall as the window's aspect asks, bounded to ``heights`` (in); the window
    grows about its centre (height or width) to fill such an axes at equal aspect, so no band of the
    frame stays empty. Fixed room (not tight or constrained layout: every frame must have the same
    size, the axes must not move) for the titles above and the legend and P(I) line below.

    Returns:
        (figure, axes, the grown window (lo [2], hi [2]) m).
    """
    w, h = window[1] - window[0]
    ax_h = float(np.clip(width * h / w, *heights))
    left, right, top, bottom = 0.75, 0.2, 0.55, 1.15  # inches
    fig_w, fig_h = width + left + right, ax_h + top + bottom
    fig = Figure(figsize=(fig_w, fig_h), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((left / fig_w, bottom / fig_h, width / fig_w, ax_h / fig_h))
    return fig, ax, _grown(window, width / ax_h)


def _grown(window: tuple[np.ndarray, np.ndarray], aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """``window`` (lo [2], hi [2]) m grown about its centre, in width or height, to ``aspect`` =
    width / height: it then fills an axes of that shape at equal aspect, no band of it left empty."""
    lo, hi = window
    size = hi - lo
    size = np.maximum(size, [size[1] * aspect, size[0] / aspect])
    centre = (lo + hi) / 2
    return centre - size / 2, centre + size / 2


