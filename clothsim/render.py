"""Render cloth states and episodes with matplotlib: shaded 3-D surfaces, boundary outlines, grasped vertices and the
planned gripper path, as side-by-side panels (prediction beside ground truth) in a PNG or an animated GIF.

Everything draws into a private `matplotlib.figure.Figure` on an Agg canvas, never through pyplot, so importing this
module changes no global matplotlib state (backend, rcParams) for anyone else in the process.

World frame: metres, y up (DESIGN.md). Matplotlib's 3-D axes have z up, so a world point (x, y, z) is drawn at
(x, -z, y): height becomes the vertical axis and the map is a proper rotation (det +1), so a view is never a mirror
image of the simulated scene (the plain swap (x, z, y) would be one). `to_plot_coords` is that map; draw anything
extra into these axes through it.

An animated GIF reuses one figure: every frame only updates the artists' data (surface vertices and shading, markers),
so a 38-frame, two-panel 40 x 40 episode renders in a few seconds.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the "3d" projection)
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from clothsim.fileio import write_atomically
from clothsim.template import Template

PANEL_COLORS = ("tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:cyan")
GRASP_COLOR = "red"
PATH_COLOR = "tab:orange"
GROUND_COLOR = (0.86, 0.86, 0.84)
GROUND_GRID = 0.05  # m between the ground grid lines (a visual scale)
LIGHT = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])  # plot frame, from upper front
DEFAULT_ELEV, DEFAULT_AZIM = 28.0, -60.0


# ------------------------------------------------------------------------------------------------
#                                      Coordinates and topology
# ------------------------------------------------------------------------------------------------

def to_plot_coords(points: np.ndarray) -> np.ndarray:
    """World (..., 3) with y up -> matplotlib 3-D (..., 3) with z up: (x, y, z) -> (x, -z, y)."""
    points = np.asarray(points)
    return np.stack([points[..., 0], -points[..., 2], points[..., 1]], axis=-1)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges used by exactly one face, (B, 2) int64 with i < j, sorted."""
    faces = np.asarray(faces, dtype=np.int64)
    pairs = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(pairs, axis=0, return_counts=True)
    return unique[counts == 1]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The boundary as closed vertex loops (each (L,) int64, first vertex not repeated), longest first.

    A garment can have several (a shirt: hem, neck, sleeves). Vertices where the boundary touches itself (more than
    two boundary edges) are walked through in edge order, so every boundary edge lands in exactly one loop.
    """
    edges = boundary_edges(faces)
    if len(edges) == 0:
        return []
    neighbours: dict[int, list[int]] = {}
    for i, j in edges.tolist():
        neighbours.setdefault(i, []).append(j)
        neighbours.setdefault(j, []).append(i)
    unused = {(i, j) for i, j in edges.tolist()}
    loops = []
    for start in sorted(neighbours):
        while any((min(start, k), max(start, k)) in unused for k in neighbours[start]):
            loop, current = [start], start
            while True:
                nxt = next((k for k in neighbours[current] if (min(current, k), max(current, k)) in unused), None)
                if nxt is None:
                    break
                unused.discard((min(current, nxt), max(current, nxt)))
                if nxt == start:
                    break
                loop.append(nxt)
                current = nxt
            loops.append(np.array(loop, dtype=np.int64))
    return sorted(loops, key=len, reverse=True)


def boundary_loop(template: Template) -> np.ndarray:
    """The template's longest boundary loop (L,) in walking order (for the grid: its 4(n-1) perimeter vertices)."""
    loops = boundary_loops(template.faces)
    if not loops:
        raise ValueError("template has no boundary (a closed surface): nothing to outline")
    return loops[0]


def gripper_path(start: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Planned gripper positions (A+1, 3): `start` (3,) then the cumulative sum of `actions` (A, 3)."""
    actions = np.asarray(actions, dtype=np.float64)
    return np.asarray(start, np.float64)[None] + np.concatenate([np.zeros((1, 3)), np.cumsum(actions, axis=0)])


# ------------------------------------------------------------------------------------------------
#                                      View: fixed limits and camera
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class View:
    """Axis limits in plot coordinates (fixed over a whole animation and all its panels) and the camera."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    elev: float = DEFAULT_ELEV
    azim: float = DEFAULT_AZIM

    @classmethod
    def fit(cls, world_points: Sequence[np.ndarray], elev: float = DEFAULT_ELEV, azim: float = DEFAULT_AZIM,
            pad: float = 0.05) -> View:
        """Limits enclosing every finite point of `world_points` (arrays (..., 3)) and the ground, padded."""
        pts = np.concatenate([to_plot_coords(np.asarray(p, np.float64)).reshape(-1, 3) for p in world_points])
        pts = pts[np.isfinite(pts).all(1)]
        if len(pts) == 0:
            raise ValueError("nothing to render: every position is non-finite")
        lo, hi = pts.min(0), pts.max(0)
        lo[2] = min(lo[2], 0.0)  # always show the ground plane
        size = max(float((hi - lo)[:2].max()), 1e-3)
        hi[2] = max(hi[2], lo[2] + 0.25 * size)  # a flat cloth still gets some height to look at
        margin = pad * float((hi - lo).max())
        lo, hi = lo - margin, hi + margin
        lo[2] = min(lo[2] + margin, 0.0)  # no empty space below the ground
        return cls(tuple(lo.tolist()), tuple(hi.tolist()), float(elev), float(azim))

    @property
    def eye(self) -> np.ndarray:
        """Unit vector from the scene towards the camera, plot coordinates."""
        e, a = np.radians(self.elev), np.radians(self.azim)
        return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])

    def apply(self, ax, ground: bool = True) -> None:
        """Limits, metric aspect (1 m is as long on every axis), camera, no axis clutter, optional ground plane."""
        lo, hi = np.array(self.lo), np.array(self.hi)
        ax.computed_zorder = False  # layers by zorder: ground < cloth < path < grasped (see draw_* below)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple((hi - lo).tolist()), zoom=1.3)  # fill the panel: axes are off
        ax.view_init(elev=self.elev, azim=self.azim)
        ax.set_axis_off()
        if ground:
            draw_ground(ax, self)


def draw_ground(ax, view: View) -> None:
    """A light quad at height 0 under the whole view with grid lines every GROUND_GRID metres (the scale)."""
    x0, y0, _ = view.lo
    x1, y1, _ = view.hi
    quad = [[(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)]]
    ax.add_collection3d(Poly3DCollection(quad, facecolors=[GROUND_COLOR], edgecolors="none", zorder=0))
    lines = [[(x, y0, 0.0), (x, y1, 0.0)] for x in np.arange(np.ceil(x0 / GROUND_GRID), x1 / GROUND_GRID) * GROUND_GRID]
    lines += [[(x0, y, 0.0), (x1, y, 0.0)] for y in np.arange(np.ceil(y0 / GROUND_GRID), y1 / GROUND_GRID) * GROUND_GRID]
    if lines:
        ax.add_collection3d(Line3DCollection(lines, colors=[(0.72, 0.72, 0.70)], linewidths=0.5, zorder=0.5))


# ------------------------------------------------------------------------------------------------
#                                      One cloth state in an axes
# ------------------------------------------------------------------------------------------------

class ClothArtist:
    """The artists of one cloth drawn into a 3-D axes; `update(positions)` moves them (animation reuses them).

    style "surface": triangles shaded by the light, the side facing the camera told apart from the other (the back is
    paler), so a fold shows as a pale flap; style "boundary": only the outline loops as lines.
    """

    def __init__(self, ax, template: Template, positions: np.ndarray, grasp_mask: np.ndarray | None = None,
                 style: str = "surface", color=PANEL_COLORS[0], label: str | None = None, linewidth: float = 1.4,
                 linestyle: str = "-", view: View | None = None):
        if style not in ("surface", "boundary"):
            raise ValueError(f"unknown style {style!r}; use 'surface' or 'boundary'")
        self.ax, self.template, self.style = ax, template, style
        self.faces = np.asarray(template.faces, dtype=np.int64)
        self.grasp_mask = None if grasp_mask is None else check_grasp_mask(grasp_mask, template)
        self.eye = (view or View((0, 0, 0), (1, 1, 1), ax.elev, ax.azim)).eye
        rgb = np.array(to_rgb(color))
        self.front_rgb, self.back_rgb = rgb + 0.15 * (1.0 - rgb), rgb + 0.6 * (1.0 - rgb)
        positions = check_state(positions, template)
        if style == "surface":
            # No antialiasing: with it, the seams between the small triangles blend with the background into moire.
            self.surface = Poly3DCollection(self._face_vertices(positions)[0], edgecolors="none", zorder=1,
                                            antialiased=False, label=label)
            ax.add_collection3d(self.surface)
        else:
            self.loops = boundary_loops(self.faces)
            if not self.loops:
                raise ValueError("template has no boundary (a closed surface): use style='surface'")
            self.outline = Line3DCollection(self._loop_segments(positions), colors=[color], linewidths=linewidth,
                                            linestyles=linestyle, zorder=1, label=label)
            ax.add_collection3d(self.outline)
        self.grasped = None
        if self.grasp_mask is not None and self.grasp_mask.any():
            (self.grasped,) = ax.plot([], [], [], linestyle="", marker="o", markersize=3.5, color=GRASP_COLOR,
                                      markeredgewidth=0, zorder=3)
        self.update(positions)

    # ---- geometry -> artist data

    def _face_vertices(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plot-frame triangles (F', 3, 3) of the faces whose corners are all finite, and that face mask (F,)."""
        tri = to_plot_coords(positions[self.faces])  # (F, 3, 3)
        finite = np.isfinite(tri).all(axis=(1, 2))
        return tri[finite], finite

    def _loop_segments(self, positions: np.ndarray) -> np.ndarray:
        p = to_plot_coords(positions)
        segs = [np.stack([p[loop], p[np.roll(loop, -1)]], axis=1) for loop in self.loops]  # (L, 2, 3) each
        return np.concatenate(segs)

    def _shade(self, tri: np.ndarray) -> np.ndarray:
        """(F', 4) RGBA: Lambert with ambient, two-sided; front/back colour by which side faces the camera."""
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        # The plot map is a proper rotation, so the cross product of plot coordinates is the plot-frame normal.
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        facing = (normal @ self.eye) >= 0.0
        base = np.where(facing[:, None], self.front_rgb, self.back_rgb)
        light = 0.35 + 0.65 * np.abs(normal @ LIGHT)
        return np.concatenate([np.clip(base * light[:, None], 0, 1), np.ones((len(tri), 1))], axis=1)

    def update(self, positions: np.ndarray) -> None:
        """Move the artists to `positions` (N, 3) world frame (non-finite vertices hide their faces)."""
        positions = np.asarray(positions, dtype=np.float64)
        if self.style == "surface":
            tri, _ = self._face_vertices(positions)
            self.surface.set_verts(tri)
            self.surface.set_facecolor(self._shade(tri))
        else:
            self.outline.set_segments(self._loop_segments(positions))
        if self.grasped is not None:
            g = to_plot_coords(positions[self.grasp_mask])
            self.grasped.set_data_3d(g[:, 0], g[:, 1], g[:, 2])


def draw_state(ax, positions: np.ndarray, template: Template, grasp_mask: np.ndarray | None = None, *,
               style: str = "surface", color=PANEL_COLORS[0], label: str | None = None, actions: np.ndarray | None = None,
               linewidth: float = 1.4, linestyle: str = "-") -> ClothArtist:
    """Draw one cloth state (N, 3) into a 3-D axes (set its limits first, e.g. `View.fit(...).apply(ax)`).

    grasp_mask (N,) marks grasped vertices in red; actions (A, 3), the planned gripper displacements from this state
    on, draw the planned path from the grasp centroid as an orange line. `label` names the artist for ax.legend().
    """
    artist = ClothArtist(ax, template, positions, grasp_mask, style=style, color=color, label=label,
                         linewidth=linewidth, linestyle=linestyle)
    if actions is not None:
        if artist.grasp_mask is None or not artist.grasp_mask.any():
            raise ValueError("actions need a grasp_mask with at least one grasped vertex to start the path from")
        actions = check_actions(actions, None)
        start = np.asarray(positions, np.float64)[artist.grasp_mask].mean(0)
        draw_gripper_path(ax, gripper_path(start, actions))
    return artist


def draw_gripper_path(ax, path_world: np.ndarray, color=PATH_COLOR, linewidth: float = 1.3):
    """The planned gripper path (A+1, 3) world frame as a line; returns the Line3D."""
    p = to_plot_coords(path_world)
    (line,) = ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, linewidth=linewidth, zorder=2)
    return line


# ------------------------------------------------------------------------------------------------
#                                      Input checks
# ------------------------------------------------------------------------------------------------

def check_state(positions: np.ndarray, template: Template) -> np.ndarray:
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape != (template.num_vertices, 3):
        raise ValueError(f"cloth state has shape {positions.shape}, expected ({template.num_vertices}, 3) "
                         "for this template")
    return positions


def check_grasp_mask(grasp_mask: np.ndarray, template: Template) -> np.ndarray:
    mask = np.asarray(grasp_mask)
    if mask.shape != (template.num_vertices,) or mask.dtype != bool:
        raise ValueError(f"grasp_mask must be a ({template.num_vertices},) bool array, got {mask.dtype} "
                         f"{mask.shape}")
    return mask


def check_actions(actions: np.ndarray, num_actions: int | None) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != 3 or len(actions) == 0:
        raise ValueError(f"actions must be (A, 3) with A >= 1, got shape {actions.shape}")
    if num_actions is not None and len(actions) != num_actions:
        raise ValueError(f"actions has {len(actions)} rows for {num_actions + 1} frames; expected {num_actions}")
    return actions


def check_panels(panels, template: Template, ndim: int) -> list[tuple[str, np.ndarray]]:
    """[(label, array)] with arrays (T, N, 3) (ndim 3) or (N, 3) (ndim 2), one T for all panels."""
    if isinstance(panels, (str, bytes)) or len(panels) == 0:
        raise ValueError("no panels to render: pass a non-empty list of (label, positions)")
    out = []
    for k, panel in enumerate(panels):
        if not (isinstance(panel, (tuple, list)) and len(panel) == 2):
            raise ValueError(f"panel {k} must be a (label, positions) pair")
        label, arr = str(panel[0]), np.asarray(panel[1], dtype=np.float64)
        expected = ((arr.shape[0] if arr.ndim == 3 else -1), template.num_vertices, 3)[3 - ndim:]
        if arr.shape != expected or (ndim == 3 and arr.shape[0] == 0):
            want = "(T, N, 3) with T >= 1" if ndim == 3 else "(N, 3)"
            raise ValueError(f"panel '{label}' has shape {arr.shape}; expected {want} with N = "
                             f"{template.num_vertices} (the template's vertices)")
        out.append((label, arr))
    if ndim == 3 and len({arr.shape[0] for _, arr in out}) != 1:
        raise ValueError(f"panels have different frame counts {[arr.shape[0] for _, arr in out]}")
    return out


# ------------------------------------------------------------------------------------------------
#                                      Figures: one frame (PNG) and an episode (GIF)
# ------------------------------------------------------------------------------------------------

def _panel_figure(labels: Sequence[str], panel_inches: float, dpi: int) -> tuple[Figure, FigureCanvasAgg, list]:
    fig = Figure(figsize=(panel_inches * len(labels), panel_inches + 0.35), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, len(labels), k + 1, projection="3d") for k in range(len(labels))]
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.9, wspace=0.0)
    for ax, label in zip(axes, labels, strict=True):
        ax.set_title(label, fontsize=10, pad=0)
    return fig, canvas, axes


def _atomic_path(out_path: str | os.PathLike, suffixes: Sequence[str]) -> Path:
    out_path = Path(out_path)
    if out_path.suffix.lower() not in suffixes:
        raise ValueError(f"output {out_path} must end in one of {', '.join(suffixes)}")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    return out_path


def render_frame(panels: Sequence[tuple[str, np.ndarray]], template: Template, grasp_mask: np.ndarray,
                 out_path: str | os.PathLike, actions: np.ndarray | None = None, *, style: str = "surface",
                 title: str | None = None, elev: float = DEFAULT_ELEV, azim: float = DEFAULT_AZIM, dpi: int = 100,
                 panel_inches: float = 4.0) -> Path:
    """Side-by-side panels of one moment, each (label, positions (N, 3)), written as PNG/PDF/SVG (atomically).

    actions (A, 3): planned gripper displacements from this moment on, drawn from each panel's grasp centroid.
    """
    out_path = _atomic_path(out_path, (".png", ".pdf", ".svg"))
    panels = check_panels(panels, template, ndim=2)
    mask = check_grasp_mask(grasp_mask, template)
    world = [arr for _, arr in panels]
    if actions is not None:
        actions = check_actions(actions, None)
        world += [gripper_path(arr[mask].mean(0), actions) for arr in world if mask.any()]
    view = View.fit(world, elev, azim)
    fig, canvas, axes = _panel_figure([label for label, _ in panels], panel_inches, dpi)
    for k, (ax, (_, arr)) in enumerate(zip(axes, panels, strict=True)):
        view.apply(ax)
        draw_state(ax, arr, template, mask, style=style, color=PANEL_COLORS[k % len(PANEL_COLORS)],
                   actions=actions if mask.any() else None)
    if title:
        fig.suptitle(title, fontsize=9, y=0.995)
    return write_atomically(out_path, lambda tmp: fig.savefig(tmp, dpi=dpi))


def render_gif(panels: Sequence[tuple[str, np.ndarray]], template: Template, grasp_mask: np.ndarray,
               out_path: str | os.PathLike, fps: float = 12, actions: np.ndarray | None = None, *,
               elev: float = DEFAULT_ELEV, azim: float = DEFAULT_AZIM, frame_dt: float | None = 0.08,
               metadata: dict | None = None, dpi: int = 80, panel_inches: float = 4.0) -> Path:
    """Animate side-by-side panels, each (label, positions (T, N, 3)), into a looping GIF written atomically.

    grasp_mask (N,) bool: grasped vertices in red. actions (T-1, 3): the gripper's planned path from the grasp
    centroid of frame 0 in orange, with a dot where the gripper is now. Axis limits are fixed over all frames and
    panels. frame_dt labels frames with simulated time (None: frame numbers only). metadata (JSON-serialisable, e.g.
    the config and seed that made the episode) is stored as the GIF's comment.
    """
    out_path = _atomic_path(out_path, (".gif",))
    panels = check_panels(panels, template, ndim=3)
    mask = check_grasp_mask(grasp_mask, template)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    num_frames = panels[0][1].shape[0]
    paths = None
    if actions is not None:
        actions = check_actions(actions, num_frames - 1)
        if not mask.any():
            raise ValueError("actions need a grasp_mask with at least one grasped vertex to start the path from")
        paths = [gripper_path(arr[0][mask].mean(0), actions) for _, arr in panels]  # (T, 3) each
    view = View.fit([arr for _, arr in panels] + (paths or []), elev, azim)

    fig, canvas, axes = _panel_figure([label for label, _ in panels], panel_inches, dpi)
    artists, grippers = [], []
    for k, (ax, (_, arr)) in enumerate(zip(axes, panels, strict=True)):
        view.apply(ax)
        artists.append(ClothArtist(ax, template, arr[0], mask, color=PANEL_COLORS[k % len(PANEL_COLORS)], view=view))
        if paths is not None:
            draw_gripper_path(ax, paths[k], linewidth=1.0)
            (dot,) = ax.plot([], [], [], linestyle="", marker="o", markersize=5, markerfacecolor="none",
                             markeredgecolor=PATH_COLOR, markeredgewidth=1.2, zorder=4)
            grippers.append(dot)
    clock = fig.text(0.01, 0.01, "", fontsize=8, color="0.3")

    frames = []
    for t in range(num_frames):
        for k, (_, arr) in enumerate(panels):
            artists[k].update(arr[t])
            if paths is not None:
                g = to_plot_coords(paths[k][t])
                grippers[k].set_data_3d([g[0]], [g[1]], [g[2]])
        stamp = f"frame {t + 1}/{num_frames}"
        clock.set_text(stamp if frame_dt is None else f"t = {t * frame_dt:.2f} s   {stamp}")
        canvas.draw()
        frames.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())

    import imageio.v3 as iio

    comment = json.dumps(metadata, sort_keys=True, default=str) if metadata else None
    extra = {"comment": comment} if comment else {}
    # Encoded in memory, then written: a failed write (no space) leaves no half-closed encoder to retry it at exit.
    data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0, **extra)
    return write_atomically(out_path, lambda tmp: tmp.write_bytes(data))
