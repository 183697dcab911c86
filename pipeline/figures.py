"""The report's figures (matplotlib Agg, PNG): per-step curves (Fig 3), sweep heatmaps (Fig 5), qualitative
snapshots (Fig 2) and per-vertex error maps before/after the residual correction (Fig 4)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from matplotlib.tri import Triangulation  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection  # noqa: E402

from clothsim.fileio import write_atomically  # noqa: E402
from clothsim.render import boundary_edges, to_plot_coords  # noqa: E402
from pipeline.metrics import EDGE_UNIT, GLOBAL_UNIT  # noqa: E402

METHOD_COLORS = {"DiT-DDPM": "tab:purple", "GNN-Only": "tab:orange", "MeshPriorDiT-Balanced": "tab:blue",
                 "MeshPriorDiT-MinMSE": "tab:green", "Oracle": "black"}


def save_figure(fig, path: Path) -> Path:
    """Write a PNG atomically and close the figure."""
    try:
        return write_atomically(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight"))
    finally:
        plt.close(fig)


# ------------------------------------------------------------------------------------------------
#                                      Figure 3: per-step error
# ------------------------------------------------------------------------------------------------

def per_step_curves(methods: dict[str, dict], task_names: Sequence[str], out_path: Path, split: str) -> Path:
    """Per-step MSE (1e-5) for every method: overall and one panel per task."""
    groups = ["overall"] + [t for t in task_names if any(t in m["metrics"]["per_task"] for m in methods.values())]
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.4), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        for label, method in methods.items():
            node = method["metrics"]["overall"] if group == "overall" else method["metrics"]["per_task"].get(group)
            if node is None:
                continue
            curve = np.asarray(node["per_step_mse"]) / GLOBAL_UNIT
            ax.plot(np.arange(1, len(curve) + 1), curve, marker=".", label=label, color=METHOD_COLORS.get(label))
        n = (methods[next(iter(methods))]["metrics"]["overall"] if group == "overall"
             else next(m["metrics"]["per_task"][group] for m in methods.values()
                       if group in m["metrics"]["per_task"]))["episodes"]
        ax.set_title(f"{group} ({n} episodes, {split})")
        ax.set_xlabel("rollout step")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("per-step MSE (1e-5 m$^2$)")
    axes[0][0].legend(fontsize=7)
    return save_figure(fig, out_path)


# ------------------------------------------------------------------------------------------------
#                                      Figure 5: gamma-lambda heatmaps
# ------------------------------------------------------------------------------------------------

def sweep_heatmaps(global_mse: np.ndarray, edge_mse: np.ndarray, gammas: Sequence[float], lambdas: Sequence[float],
                   selected: dict, horizon: int, out_path: Path) -> Path:
    """Global (1e-5) and Edge-strain (1e-3) MSE over the grid, Balanced (solid) and MinMSE (dashed) outlined."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), layout="constrained")
    for ax, grid, unit, title in ((axes[0], global_mse, GLOBAL_UNIT, f"{horizon}-step Global MSE (1e-5)"),
                                  (axes[1], edge_mse, EDGE_UNIT, f"{horizon}-step Edge-strain MSE (1e-3)")):
        values = np.asarray(grid) / unit
        im = ax.imshow(values, cmap="viridis_r", aspect="auto", origin="lower")
        mid = 0.5 * (np.nanmin(values) + np.nanmax(values))
        for i in range(values.shape[0]):
            for j in range(values.shape[1]):
                # viridis_r is light at low values: dark text there, light text on the dark high values.
                ax.text(j, i, f"{values[i, j]:.3g}", ha="center", va="center", fontsize=7,
                        color="black" if values[i, j] < mid else "white")
        for key, style in (("balanced", "-"), ("minmse", "--")):
            i, j = list(gammas).index(selected[key]["gamma"]), list(lambdas).index(selected[key]["lambda"])
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", lw=2, ls=style))
        ax.set_xticks(range(len(lambdas)), [f"{v:g}" for v in lambdas])
        ax.set_yticks(range(len(gammas)), [f"{v:g}" for v in gammas])
        ax.set_xlabel("lambda (Jacobi smoothing)")
        ax.set_ylabel("gamma (residual gain)")
        ax.set_title(title)
        fig.colorbar(im, ax=ax)
    fig.suptitle("red outline: Balanced (solid), MinMSE (dashed)", fontsize=9)
    return save_figure(fig, out_path)


def residual_smoothing(base: np.ndarray, e_raw: np.ndarray, e_topo: np.ndarray, grasp_mask: np.ndarray,
                       stats: dict[str, tuple[float, float]], lam: float, title: str, out_path: Path,
                       magnify: float = 4.0) -> Path:
    """Figure 5, top row: the raw position residual and its topology-aware counterpart at one step, drawn as arrows
    from the prior's vertex positions projected on the x-z plane (magnified), with raw -> smoothed statistics."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), layout="constrained", sharex=True, sharey=True)
    free = ~grasp_mask
    scale = magnify
    summary = ", ".join(f"{name} {a:.3g} -> {b:.3g}" for name, (a, b) in stats.items())
    for ax, e, label in ((axes[0], e_raw, "raw residual (lambda = 0)"),
                         (axes[1], e_topo, f"topology-aware (lambda = {lam:g})")):
        ax.quiver(base[free, 0], base[free, 2], e[free, 0] * scale, e[free, 2] * scale, angles="xy",
                  scale_units="xy", scale=1.0, width=0.002, color="tab:green")
        ax.scatter(base[grasp_mask, 0], base[grasp_mask, 2], color="red", s=12, label="grasped")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_title(f"{label}, x{magnify:g}", fontsize=9)
    axes[0].set_ylabel("z (m)")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"{title}\n{summary}", fontsize=9)
    return save_figure(fig, out_path)


# ------------------------------------------------------------------------------------------------
#                                      Figure 2: qualitative rollouts
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SnapshotRow:
    """One task's rollout for Figure 2 (numpy, physical units)."""

    title: str
    observed_last: np.ndarray    # (N, 3) last observed state q_t
    prediction: np.ndarray       # (T, N, 3)
    target: np.ndarray           # (T, N, 3)
    actions: np.ndarray          # (T, 3) planned gripper displacements a_{t+1..t+T}
    grasp_mask: np.ndarray       # (N,) bool


def rollout_snapshots(rows: Sequence[SnapshotRow], faces: np.ndarray, snapshots: int, out_path: Path) -> Path:
    """Rows = tasks, columns = snapshots: predicted (blue) vs ground-truth (gray) boundary, grasped vertices (red),
    planned gripper path (orange)."""
    boundary = boundary_edges(faces)
    cols = max(1, snapshots)
    fig = plt.figure(figsize=(2.6 * cols, 2.6 * len(rows)))
    for r, row in enumerate(rows):
        T = row.prediction.shape[0]
        steps = np.unique(np.linspace(1, T, cols).round().astype(int))
        all_pts = to_plot_coords(np.concatenate([row.prediction, row.target, row.observed_last[None]]).reshape(-1, 3))
        lo, hi = all_pts.min(0), all_pts.max(0)
        grasp_path = row.observed_last[row.grasp_mask].mean(0) + np.concatenate(
            [np.zeros((1, 3)), np.cumsum(row.actions, axis=0)])            # (T+1, 3)
        for c, step in enumerate(steps):
            ax = fig.add_subplot(len(rows), cols, r * cols + c + 1, projection="3d")
            for positions, color, lw in ((row.target[step - 1], "0.55", 1.2), (row.prediction[step - 1], "tab:blue", 1.4)):
                segs = to_plot_coords(positions[boundary])                       # (B, 2, 3)
                ax.add_collection3d(Line3DCollection(segs, colors=color, linewidths=lw))
            path = to_plot_coords(grasp_path)
            ax.plot(path[:, 0], path[:, 1], path[:, 2], color="tab:orange", lw=1.2)
            g = to_plot_coords(row.prediction[step - 1][row.grasp_mask])
            ax.scatter(g[:, 0], g[:, 1], g[:, 2], color="red", s=8, depthshade=False)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_zlim(lo[2], hi[2])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_zticks([])
            ax.set_title(f"{row.title}  step {step}" if c == 0 else f"step {step}", fontsize=8)
    fig.suptitle("blue: prediction, gray: ground truth, red: grasped vertices, orange: planned actions", fontsize=9)
    return save_figure(fig, out_path)


# ------------------------------------------------------------------------------------------------
#                                      Figure 4: per-vertex errors before / after the residual
# ------------------------------------------------------------------------------------------------

def error_maps(uv: np.ndarray, faces: np.ndarray, error_prior: np.ndarray, error_final: np.ndarray,
               correction: np.ndarray, grasp_mask: np.ndarray, title: str, out_path: Path) -> Path:
    """Per-vertex position error (mm) of GNN-Only and MeshPriorDiT on the material layout, plus |correction|."""
    tri = Triangulation(uv[:, 0], uv[:, 1], faces)
    vmax = float(max(error_prior.max(), error_final.max(), 1e-12)) * 1e3
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    panels = ((error_prior * 1e3, f"(a) GNN-Only error, mean {error_prior.mean() * 1e3:.2f} mm", vmax, "magma"),
              (error_final * 1e3, f"(b) MeshPriorDiT error, mean {error_final.mean() * 1e3:.2f} mm", vmax, "magma"),
              (correction * 1e3, "(c) |MeshPriorDiT - GNN-Only| (mm)", None, "viridis"))
    for ax, (values, label, top, cmap) in zip(axes, panels, strict=True):
        im = ax.tripcolor(tri, values, shading="gouraud", cmap=cmap, vmin=0.0, vmax=top)
        ax.scatter(uv[grasp_mask, 0], uv[grasp_mask, 1], color="cyan", s=10, label="grasped")
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(label, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, out_path)
