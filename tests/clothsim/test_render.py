"""Rendering: GIF/PNG content, boundary loops, input checks, atomic writes, the demo end to end (tiny cloths)."""

import json
import warnings

import imageio.v3 as iio
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from clothsim import SimConfig, grid_template, save_template
from clothsim.demo import run_demo
from clothsim.render import (
    View,
    boundary_loop,
    boundary_loops,
    draw_state,
    gripper_path,
    render_frame,
    render_gif,
    to_plot_coords,
)

GRID = grid_template(6, 6, spacing=0.05)  # 0.25 m square, 36 vertices


def lifted_corner_episode(frames: int = 4):
    """A corner lifted 5 cm per frame, its neighbours half as much: positions (T, N, 3), mask (N,), actions (T-1, 3)."""
    rest = GRID.rest_positions.astype(np.float64)
    mask = np.zeros(GRID.num_vertices, bool)
    mask[0] = True
    weight = np.exp(-np.linalg.norm(rest - rest[0], axis=1) / 0.1)
    actions = np.tile([0.0, 0.05, 0.0], (frames - 1, 1))
    lift = np.concatenate([[0.0], np.cumsum(actions[:, 1])])
    positions = rest[None] + lift[:, None, None] * weight[None, :, None] * np.array([0.0, 1.0, 0.0])
    return positions.astype(np.float32), mask, actions.astype(np.float32)


def red_pixels(image: np.ndarray) -> int:
    r, g, b = (image[..., k].astype(int) for k in range(3))
    return int(((r > 200) & (g < 80) & (b < 80)).sum())


# ------------------------------------------------------------------------------------------------
#                                      Topology and coordinates
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("nx, ny", [(6, 6), (4, 7)])
def test_boundary_loop_of_a_grid_is_its_perimeter_in_order(nx, ny):
    loop = boundary_loop(grid_template(nx, ny))
    rows, cols = np.divmod(loop, nx)  # vertex i = row * nx + col
    assert len(loop) == 2 * (nx - 1) + 2 * (ny - 1) == len(set(loop.tolist()))
    assert ((rows == 0) | (rows == ny - 1) | (cols == 0) | (cols == nx - 1)).all()
    # Walking order: consecutive vertices (cyclically) are grid neighbours one step apart.
    steps = np.abs(np.diff(np.stack([rows, cols], 1), axis=0, append=np.stack([rows, cols], 1)[:1]))
    assert (steps.sum(1) == 1).all()


def test_boundary_loops_of_two_separate_patches():
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [6, 8, 7]])
    loops = boundary_loops(faces)
    assert [len(lp) for lp in loops] == [5, 4]
    assert sorted(loops[0].tolist()) == [4, 5, 6, 7, 8] and sorted(loops[1].tolist()) == [0, 1, 2, 3]


def test_plot_coordinates_put_height_up_without_mirroring():
    world = np.eye(3)
    plot = to_plot_coords(world)
    assert plot[1].tolist() == [0, 0, 1]  # world y (up) -> plot z (up)
    assert np.linalg.det(plot) == pytest.approx(1.0)  # a rotation: the view is never a mirror image


def test_gripper_path_accumulates_actions():
    path = gripper_path(np.array([1.0, 0.0, 0.0]), np.array([[0.0, 0.1, 0.0], [0.2, 0.0, 0.0]]))
    np.testing.assert_allclose(path, [[1.0, 0.0, 0.0], [1.0, 0.1, 0.0], [1.2, 0.1, 0.0]])


def test_view_limits_cover_everything_and_the_ground():
    positions, _, _ = lifted_corner_episode()
    view = View.fit([positions])
    plot = to_plot_coords(positions.reshape(-1, 3))
    assert (plot >= np.array(view.lo)).all() and (plot <= np.array(view.hi)).all()
    assert view.lo[2] <= 0.0


# ------------------------------------------------------------------------------------------------
#                                      GIF and PNG
# ------------------------------------------------------------------------------------------------

def test_gif_has_every_frame_the_cloth_moves_and_grasp_is_red(tmp_path):
    positions, mask, actions = lifted_corner_episode(frames=4)
    out = render_gif([("moving", positions), ("still", np.repeat(positions[:1], 4, axis=0))], GRID, mask,
                     tmp_path / "ep.gif", actions=actions, metadata={"seed": 7})
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 4 and frames.shape[-1] == 3
    for frame in frames:
        assert frame.reshape(-1, 3).std(0).max() > 20  # not blank
        assert red_pixels(frame) > 0  # grasped vertices marked
    left, right = frames[:, :, : frames.shape[2] // 2], frames[:, :, frames.shape[2] // 2:]
    assert np.abs(left[3].astype(int) - left[0]).sum() > 0  # the lifted cloth's panel changes
    # The still panel changes only where the gripper marker moves along the path: far less than the moving one.
    assert np.abs(right[3].astype(int) - right[0]).sum() < 0.5 * np.abs(left[3].astype(int) - left[0]).sum()
    assert json.loads(Image.open(out).info["comment"]) == {"seed": 7}
    assert [p.name for p in tmp_path.iterdir()] == ["ep.gif"]  # no temp file left


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    positions, mask, _ = lifted_corner_episode(frames=2)

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(iio, "imwrite", broken)
    with pytest.raises(OSError, match="disk full"):
        render_gif([("a", positions)], GRID, mask, tmp_path / "ep.gif")
    assert list(tmp_path.iterdir()) == []


def test_png_frame_and_boundary_style_into_given_axes(tmp_path):
    positions, mask, actions = lifted_corner_episode()
    out = render_frame([("pred", positions[2]), ("true", positions[1])], GRID, mask, tmp_path / "f.png",
                       actions=actions[2:], style="boundary", title="step 2")
    image = iio.imread(out)
    assert image.shape[0] > 100 and red_pixels(image[..., :3]) > 0

    fig = Figure()
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    View.fit([positions]).apply(ax)
    artist = draw_state(ax, positions[3], GRID, mask, style="boundary", color="tab:blue", label="prediction",
                        actions=actions[:1])
    canvas.draw()
    segments = artist.outline.get_segments()  # projected on draw
    assert len(segments) == 4 * (6 - 1)  # one segment per perimeter edge
    handles, labels = ax.get_legend_handles_labels()
    assert "prediction" in labels


# ------------------------------------------------------------------------------------------------
#                                      Bad input
# ------------------------------------------------------------------------------------------------

def test_bad_inputs_are_named(tmp_path):
    positions, mask, actions = lifted_corner_episode()
    out = tmp_path / "x.gif"
    with pytest.raises(ValueError, match="no panels"):
        render_gif([], GRID, mask, out)
    with pytest.raises(ValueError, match="expected .*N = 36"):
        render_gif([("a", positions[:, :30])], GRID, mask, out)
    with pytest.raises(ValueError, match="expected"):
        render_gif([("a", positions[0])], GRID, mask, out)  # one state, not a sequence
    with pytest.raises(ValueError, match="different frame counts"):
        render_gif([("a", positions), ("b", positions[:2])], GRID, mask, out)
    with pytest.raises(ValueError, match="grasp_mask"):
        render_gif([("a", positions)], GRID, mask[:5], out)
    with pytest.raises(ValueError, match="actions has 2 rows"):
        render_gif([("a", positions)], GRID, mask, out, actions=actions[:2])
    with pytest.raises(ValueError, match=r"\.gif"):
        render_gif([("a", positions)], GRID, mask, tmp_path / "x.mp4")
    with pytest.raises(ValueError, match="expected"):
        render_frame([("a", positions)], GRID, mask, tmp_path / "x.png")  # a sequence, not a state
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------
#                                      Demo
# ------------------------------------------------------------------------------------------------

def test_demo_renders_a_simulated_episode_with_its_provenance(tmp_path):
    mesh = save_template(grid_template(8, 8), tmp_path / "cloth.obj")
    # Validity limits set wide / impossibly tight so the test checks the demo's handling, not the solver's tuning.
    config = SimConfig(episode_frames=5, max_strain=10.0, max_speed=100.0, max_penetration=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a valid episode warns nothing
        out = run_demo("vertical-lift", seed=3, out=tmp_path / "demo.gif", mesh=mesh, config=config)
    assert iio.imread(out, index=None).shape[0] == 5
    meta = json.loads(Image.open(out).info["comment"])
    assert (meta["task"], meta["seed"], meta["valid"]) == ("vertical-lift", 3, True)
    assert meta["sim_config"]["episode_frames"] == 5

    strict = SimConfig(episode_frames=5, max_strain=1e-12)
    with pytest.warns(UserWarning, match="rejected .*edge strain"):
        run_demo("vertical-lift", seed=3, out=tmp_path / "rejected.gif", mesh=mesh, config=strict)
    assert (tmp_path / "rejected.gif").is_file()
    with pytest.raises(ValueError, match="unknown task 'fold'"):
        run_demo("fold", seed=3, out=tmp_path / "x.gif")
    with pytest.raises(FileNotFoundError):
        run_demo("diagonal-fold", seed=3, out=tmp_path / "x.gif", mesh=tmp_path / "missing.obj")
