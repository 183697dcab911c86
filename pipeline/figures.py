"""The report's figures (matplotlib Agg, PNG): per-step curves (Fig 3), sweep heatmaps (Fig 5), qualitative
snapshots (Fig 2), per-vertex error maps before/after the residual correction (Fig 4), learning curves and the
accuracy-against-sampling-cost curves."""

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
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from clothsim.fileio import write_atomically  # noqa: E402
from clothsim.render import to_plot_coords  # noqa: E402
from pipeline.learning import warm_start_offset, with_origin  # noqa: E402
from pipeline.metrics import EDGE_UNIT, GLOBAL_UNIT  # noqa: E402

METHOD_COLORS = {"DiT-DDPM": "tab:purple", "GNN-Only": "tab:orange", "MeshPriorDiT-Balanced": "tab:blue",
                 "MeshPriorDiT-MinMSE": "tab:green", "Hold-still": "0.45", "Constant-velocity": "tab:brown",
                 "Oracle": "black"}
BASELINE_STYLE = {"Hold-still": "--", "Constant-velocity": ":"}  # the floors, drawn apart from learned models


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
            ax.plot(np.arange(1, len(curve) + 1), curve, marker="." if label not in BASELINE_STYLE else None,
                    ls=BASELINE_STYLE.get(label, "-"), label=label, color=METHOD_COLORS.get(label))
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


def residual_smoothing(uv: np.ndarray, faces: np.ndarray, e_raw: np.ndarray, e_topo: np.ndarray,
                       grasp_mask: np.ndarray, stats: dict[str, tuple[float, float]], lam: float, title: str,
                       out_path: Path) -> Path:
    """Figure 5, top row: the magnitude (mm) of the raw position residual and of its topology-aware counterpart at
    one step, on the material layout with one colour scale, and the difference the smoothing made; raw -> smoothed
    statistics in the title. On the layout, a residual that varies from vertex to vertex reads as speckle."""
    tri = Triangulation(uv[:, 0], uv[:, 1], faces)
    raw, topo = 1e3 * np.linalg.norm(e_raw, axis=-1), 1e3 * np.linalg.norm(e_topo, axis=-1)
    change = 1e3 * np.linalg.norm(e_topo - e_raw, axis=-1)
    top = float(max(raw.max(), topo.max(), 1e-6))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), layout="constrained")
    panels = ((raw, "raw residual |e_raw| (lambda = 0)", top, "magma"),
              (topo, f"topology-aware |e_topo| (lambda = {lam:g})", top, "magma"),
              (change, "|e_topo - e_raw|", float(max(change.max(), 1e-6)), "viridis"))
    for ax, (values, text, vmax, cmap) in zip(axes, panels, strict=True):
        im = ax.tripcolor(tri, values, shading="gouraud", cmap=cmap, vmin=0.0, vmax=vmax)
        ax.scatter(uv[grasp_mask, 0], uv[grasp_mask, 1], color="cyan", s=10)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(text, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046, label="mm")
    summary = ", ".join(f"{name} {a:.3g} -> {b:.3g}" for name, (a, b) in stats.items())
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


def _shaded_mesh(ax, positions: np.ndarray, faces: np.ndarray, color: str, light: np.ndarray) -> None:
    """One mesh as a Lambert-shaded surface (two-sided: cloth has no inside)."""
    tris = to_plot_coords(positions)[faces]                                           # (F, 3, 3)
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-12)
    shade = 0.35 + 0.65 * np.abs(normals @ light)                                     # (F,)
    base = np.asarray(matplotlib.colors.to_rgb(color))
    ax.add_collection3d(Poly3DCollection(tris, facecolors=shade[:, None] * base, edgecolors="none"))


def rollout_snapshots(rows: Sequence[SnapshotRow], faces: np.ndarray, snapshots: int, out_path: Path) -> Path:
    """Per task two rows, prediction (blue) above ground truth (gray), as shaded surfaces at the same snapshots and
    the same view; grasped vertices red, the planned gripper path orange."""
    cols = max(1, snapshots)
    faces = np.asarray(faces)
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    fig = plt.figure(figsize=(2.5 * cols, 2.4 * 2 * len(rows)))
    for r, row in enumerate(rows):
        T = row.prediction.shape[0]
        steps = np.unique(np.linspace(1, T, cols).round().astype(int))
        all_pts = to_plot_coords(np.concatenate([row.prediction, row.target, row.observed_last[None]]).reshape(-1, 3))
        lo, hi = all_pts.min(0), all_pts.max(0)
        centre, half = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
        grasp_path = to_plot_coords(row.observed_last[row.grasp_mask].mean(0) + np.concatenate(
            [np.zeros((1, 3)), np.cumsum(row.actions, axis=0)]))                     # (T+1, 3)
        for k, (frames, color, name) in enumerate(((row.prediction, "tab:blue", "prediction"),
                                                   (row.target, "0.6", "ground truth"))):
            for c, step in enumerate(steps):
                # Fixed draw order (mesh, path, grasped vertices): matplotlib's per-artist depth sort would hide
                # the path and the grasped vertices behind the surface.
                ax = fig.add_subplot(2 * len(rows), cols, (2 * r + k) * cols + c + 1, projection="3d",
                                     computed_zorder=False)
                _shaded_mesh(ax, frames[step - 1], faces, color, light)
                ax.plot(grasp_path[:, 0], grasp_path[:, 1], grasp_path[:, 2], color="tab:orange", lw=1.0, zorder=2)
                g = to_plot_coords(frames[step - 1][row.grasp_mask])
                ax.scatter(g[:, 0], g[:, 1], g[:, 2], color="red", s=6, depthshade=False, zorder=3)
                for axis, set_lim in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
                    set_lim(centre[axis] - half, centre[axis] + half)
                ax.set_box_aspect((1, 1, 1))
                ax.view_init(elev=28, azim=-60)
                ax.set_xticks([])
                ax.set_yticks([])
                ax.set_zticks([])
                head = f"{row.title}: {name}" if c == 0 else ""
                ax.set_title(f"{head}\nstep {step}" if head else f"step {step}", fontsize=7)
    fig.suptitle("blue: prediction, gray: ground truth (same steps, same view); red: grasped vertices; orange: "
                 "planned gripper path", fontsize=9)
    return save_figure(fig, out_path)


# ------------------------------------------------------------------------------------------------
#                                      Figure 4: per-vertex errors before / after the residual
# ------------------------------------------------------------------------------------------------

def error_maps(uv: np.ndarray, faces: np.ndarray, error_prior: np.ndarray, error_final: np.ndarray,
               correction: np.ndarray, grasp_mask: np.ndarray, title: str, out_path: Path,
               label: str = "MeshPriorDiT") -> Path:
    """Per-vertex position error (mm) of GNN-Only and MeshPriorDiT on the material layout (one colour scale), plus
    the magnitude of the correction between them (its own scale, from 0)."""
    tri = Triangulation(uv[:, 0], uv[:, 1], faces)
    vmax = float(max(error_prior.max(), error_final.max(), 1e-9)) * 1e3
    corr_max = float(correction.max()) * 1e3
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), layout="constrained")
    panels = ((error_prior * 1e3, f"(a) GNN-Only error\nmean {error_prior.mean() * 1e3:.2f} mm", vmax, "magma"),
              (error_final * 1e3, f"(b) {label} error\nmean {error_final.mean() * 1e3:.2f} mm", vmax, "magma"),
              (correction * 1e3, f"(c) |{label} - GNN-Only|\nmax {corr_max:.2f} mm", max(corr_max, 1e-6),
               "viridis"))
    for ax, (values, text, top, cmap) in zip(axes, panels, strict=True):
        im = ax.tripcolor(tri, values, shading="gouraud", cmap=cmap, vmin=0.0, vmax=top)
        ax.scatter(uv[grasp_mask, 0], uv[grasp_mask, 1], color="cyan", s=10, label="grasped")
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(text, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046, label="mm")
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, out_path)


# ------------------------------------------------------------------------------------------------
#                                      Learning curves
# ------------------------------------------------------------------------------------------------

def _smooth(values: np.ndarray, window: int = 5) -> np.ndarray:
    if len(values) < window:
        return values
    kernel = np.ones(window) / window
    return np.convolve(np.pad(values, (window // 2, window - 1 - window // 2), mode="edge"), kernel, mode="valid")


def learning_curves(curves: dict, out_path: Path) -> Path:
    """Rows = models; columns: loss against step (training, smoothed, and validation), validation loss against
    training minutes, rollout-probe error against training minutes beside Hold-still's. A warm-started model's
    curve follows its origin's (learning.with_origin), a dotted line at the warm start."""
    kinds = list(curves)
    fig, axes = plt.subplots(len(kinds), 3, figsize=(14, 3.3 * len(kinds)), squeeze=False, layout="constrained")
    for row, kind in zip(axes, kinds, strict=True):
        c = with_origin(curves[kind])
        if c.origin:
            start_steps, start_s = warm_start_offset(c)
            for ax, x in zip(row, (start_steps, start_s / 60.0, start_s / 60.0), strict=True):
                ax.axvline(x, color="0.3", ls=":", lw=1, label="warm start")
        label = {"prior": "mesh prior (GNN-Only)", "residual": "Residual DiT", "ddpm": "DiT-DDPM"}[kind]
        steps = np.array([r["step"] for r in c.train])
        loss = np.array([r["loss"] for r in c.train])
        key = c.val_key()
        vsteps = np.array([r["step"] for r in c.val])
        vloss = np.array([r[key] for r in c.val])
        vmin = np.array([r.get("train_s", np.nan) for r in c.val]) / 60.0
        row[0].plot(steps, loss, color="0.75", lw=0.8, label="train (per log step)")
        row[0].plot(steps, _smooth(loss), color="tab:blue", lw=1.2, label="train (smoothed)")
        if len(vsteps):
            row[0].plot(vsteps, vloss, "o-", color="tab:red", ms=3, label=f"validation ({key})")
        row[0].set_xlabel("step")
        row[0].set_ylabel("loss")
        row[0].set_title(f"{label}: loss against step", fontsize=9)
        row[0].set_yscale("log")
        row[0].legend(fontsize=7)
        row[1].set_title(f"{label}: validation loss against training time", fontsize=9)
        if len(vsteps):
            row[1].plot(vmin, vloss, "o-", color="tab:red", ms=3)
            row[1].set_xlabel("training minutes")
            row[1].set_ylabel(key)
            row[1].set_yscale("log")
        else:
            _no_data(row[1], "no validation logged (val_every = 0)")
        probe = c.probe_key()
        if probe is not None:
            model = np.array([r.get(probe, np.nan) for r in c.val]) / GLOBAL_UNIT
            hold = np.array([r.get(probe.replace("probe_", "probe_hold_"), np.nan) for r in c.val]) / GLOBAL_UNIT
            row[2].plot(vmin, model, "o-", color="tab:blue", ms=3, label=label)
            row[2].plot(vmin, hold, "--", color="0.45", label="Hold-still")
            row[2].set_yscale("log")
            row[2].legend(fontsize=7)
            horizon = probe.removeprefix("probe_rollout").removesuffix("_mse")
            row[2].set_ylabel(f"{horizon}-step Global MSE (1e-5)")
            row[2].set_title(f"{label}: validation rollouts against training time", fontsize=9)
            row[2].set_xlabel("training minutes")
        else:
            _no_data(row[2], "no rollout probe logged (probe_episodes = 0 or val_every = 0)")
        for ax in row:
            ax.grid(alpha=0.3)
    return save_figure(fig, out_path)


def _no_data(ax, note: str) -> None:
    """A panel with nothing to draw says why instead of showing empty axes."""
    ax.text(0.5, 0.5, note, ha="center", va="center", transform=ax.transAxes, fontsize=8, wrap=True)
    ax.set_axis_off()


def _nfe_ticks(ax, nfes) -> None:
    """The NFE values tried as plain numbers on the log axis (not 2x10^0, 3x10^0)."""
    from matplotlib.ticker import NullLocator

    ax.set_xticks(nfes, [str(n) for n in nfes])
    ax.xaxis.set_minor_locator(NullLocator())


def prior_step_error(curve, out_path: Path) -> Path:
    """The prior's one-step position RMSE (mm, free vertices, validation) against training minutes, beside the
    one-step error of Hold-still and Constant-velocity on the same windows."""
    curve = with_origin(curve)  # a warm start's origin first, as in learning_curves
    sfx = "_ema" if curve.val and "val_step_rmse_m_ema" in curve.val[-1] else ""
    minutes = np.array([r.get("train_s", np.nan) for r in curve.val]) / 60.0
    fig, ax = plt.subplots(figsize=(6, 3.6), layout="constrained")
    for key, label, style, color in ((f"val_step_rmse_m{sfx}", "mesh prior", "o-", "tab:orange"),
                                     (f"val_hold_step_rmse_m{sfx}", "Hold-still", "--", "0.45"),
                                     (f"val_cv_step_rmse_m{sfx}", "Constant-velocity", ":", "tab:brown")):
        ax.plot(minutes, [1e3 * r.get(key, np.nan) for r in curve.val], style, color=color, ms=3, label=label)
    ax.set_xlabel("training minutes")
    ax.set_ylabel("one-step RMSE, free vertices (mm)")
    ax.set_title("prior: one-step error on validation windows", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, out_path)


# ------------------------------------------------------------------------------------------------
#                                      Accuracy against sampling cost
# ------------------------------------------------------------------------------------------------

def nfe_curves(result: dict, out_path: Path) -> Path:
    """Global MSE at each horizon against NFE (log), Heun and Euler, the prior alone as a line; wall time beside."""
    horizons = result["horizons"]
    rows = result["rows"]
    prior = next((r for r in rows if r["nfe"] == 0), None)
    nfes = sorted({r["nfe"] for r in rows if r["nfe"] > 0})
    fig, axes = plt.subplots(1, len(horizons) + 1, figsize=(4.4 * (len(horizons) + 1), 3.5), layout="constrained")
    for ax, h in zip(axes, horizons, strict=False):
        for solver, marker in (("heun", "o-"), ("euler", "s--")):
            pts = sorted((r["nfe"], r["global_mse"][str(h)] / GLOBAL_UNIT) for r in rows if r["solver"] == solver)
            if pts:
                ax.plot(*zip(*pts, strict=True), marker, ms=4, label=solver)
        if prior is not None:
            ax.axhline(prior["global_mse"][str(h)] / GLOBAL_UNIT, color="tab:orange", ls=":", label="prior alone")
        ax.set_xscale("log")
        _nfe_ticks(ax, nfes)
        ax.set_xlabel("NFE per window")
        ax.set_ylabel(f"{h}-step Global MSE (1e-5)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[-1]
    for solver, marker in (("heun", "o-"), ("euler", "s--")):
        pts = sorted((r["nfe"], r["ms_per_window"]) for r in rows if r["solver"] == solver)
        if pts:
            ax.plot(*zip(*pts, strict=True), marker, ms=4, label=solver)
    ax.set_xscale("log")
    _nfe_ticks(ax, nfes)
    ax.set_yscale("log")
    ax.set_xlabel("NFE per window")
    ax.set_ylabel(f"ms per window ({result['device']})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle(f"MeshPriorDiT at gamma={result['gamma']:g}, lambda={result['lambda']:g}: accuracy against sampling "
                 f"cost ({result['split']}, {result['episodes']} episodes)", fontsize=9)
    return save_figure(fig, out_path)
