"""The results file's text: the parameter mapping, the table of rows, the ratio line and where the comparison
favours one side."""

import os

import numpy as np

from bench.peers.engines import NewtonSetup
from bench.peers.problem import MAX_FOLD_DRIFT
from bench.peers.rows import newton_setups
from clothsim.config import SimConfig
from clothsim.tasks import TASK_NAMES

TITLE = "# clothsim beside NVIDIA Newton"


def newton_mapping(config: SimConfig) -> dict:
    """clothsim's parameters and what each becomes in Newton (the table in results/bench-peers.md)."""
    ground = NewtonSetup.contact_ke
    rows_by_ke: dict[float, list[str]] = {}  # each stiffer ground once, with every row that uses it
    for i, s in enumerate(newton_setups()):
        if s.solver != "xpbd" and s.contact_ke != ground:
            rows_by_ke.setdefault(s.contact_ke, []).append(str(i))
    other = "; ".join(f"{ke:.0e} in row{'s' * (len(rows) > 1)} {', '.join(rows)}" for ke, rows in rows_by_ke.items())
    return {
        "cloth": "40 x 40 `add_cloth_grid` at 0.00625 m (same vertex order and quad diagonals as clothsim's grid)",
        "mass": f"clothsim's lumped masses, {config.areal_density} kg/m^2 (add_cloth_grid's uniform mass overwritten)",
        "gravity": f"{config.gravity} m/s^2 along -z",
        "ground friction": f"{config.ground_friction} (ground shape mu and model.soft_contact_mu)",
        "self friction": f"{config.self_friction} (model.particle_mu, XPBD); VBD/Style3D: one mu for all contacts",
        "collision distance": f"{config.collision_distance} m: particle radius {config.collision_distance / 2} "
                              "(XPBD pairs), VBD self-contact margin = collision distance, gap = clothsim's skin, "
                              "Style3D's own contact thickness (2 x its default 3 mm radius, not set)",
        "ground contact": "Newton's soft contacts; VBD/Style3D: model.soft_contact_ke = the row's contact ke "
                          f"({ground:.0e} N/m; {other}), XPBD: positional (no stiffness)",
        "stretch / shear / bend": f"1 / compliance = {1 / config.stretch_compliance:.3g} / "
                                  f"{1 / config.shear_compliance:.3g} / {1 / config.bend_compliance:.3g} N/m",
        "control step": f"{config.frame_dt} s; the pinch written every substep",
    }



def fmt(value, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and not np.isfinite(value)) else format(value, spec)


def render(results: list[dict]) -> str:
    """The section's body under bench/provenance.py's title and provenance lines (newton's version among them)."""
    lines = [f"- load average (1, 5, 15 min): {', '.join(f'{x:.2f}' for x in os.getloadavg())}", "",
             "| engine, configuration | batch | threads | steps | env-steps/s median (best) | x clothsim | max strain | "
             "p99 strain | closest pair (cd) | penetration (m) | pinch error (m) | fold drift (sides) | "
             "setup s (build / solver) | checks |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    base = {r["batch"]: r["env_steps_per_s"] for r in results if r["engine"] == "clothsim" and "env_steps_per_s" in r}
    for r in results:
        if "env_steps_per_s" not in r:
            lines.append(f"| {r['engine']} | {r['batch']} | | | | | | | | | | | | {r['verdict']} |")
            continue
        ratio = r["env_steps_per_s"] / base[r["batch"]] if r["batch"] in base else None
        setup = f"{r['setup_seconds']:.1f}"
        if "build_seconds" in r:
            setup += f" ({r['build_seconds']:.1f} / {r['solver_seconds']:.1f})"
        lines.append(
            f"| {r['engine']} | {r['batch']} | {r['threads']} | {r['steps']} | {fmt(r['env_steps_per_s'], ',.2f')} "
            f"({fmt(r['best_env_steps_per_s'], ',.2f')}) | {fmt(ratio, '.3f')} | {fmt(r['max_strain'], '.3f')} | "
            f"{fmt(r['p99_strain'], '.3f')} | {fmt(r['closest'], '.2f')} | {fmt(r['penetration'], '.1e')} | "
            f"{fmt(r['pinch_error'], '.1e')} | {fmt(r['fold_drift'], '.3f')} | {setup} | {r['verdict']} |")
    episodes = sorted({r["episodes"] for r in results if "episodes" in r})
    lines += ["", f"Quality figures over the first {', '.join(map(str, episodes))} episode(s) of each batch and the "
              "row's control steps (all 37 unless a repeat was cut short: `--max-row-s` or SIGTERM); 'x clothsim' is "
              "the row's rate over clothsim's at the same batch; setup: model build, solver, kernel load, graph "
              "capture."]
    lines += ["", ratio_line(results)]
    return "\n".join(lines)


def episodes_covered(row: dict) -> str:
    """Which episodes a row's checks cover: the first `episodes` of the batch, of the tasks `batch_metrics` listed."""
    q, tasks = row["episodes"], row["tasks"]
    if len(tasks) == len(TASK_NAMES):
        return f"{q} episodes, all three tasks"
    return f"{q} episode{'s' if q > 1 else ''}: {', '.join(tasks)} only"


def whole_episodes(row: dict) -> bool:
    """Whether a row's steps are its episodes' all (not a repeat cut short, nor fewer asked by `--steps`)."""
    return row["steps"] == row["episode_steps"]


def cut_short(row: dict) -> str:
    return "" if whole_episodes(row) else f"; over {row['steps']} of {row['episode_steps']} steps"


def ratio_line(results: list[dict]) -> str:
    """Per batch: clothsim over the fastest valid Newton row; where none is valid, over the fastest Newton row at
    all and over the closest to valid (`shortfall`) among the rows that ran whole episodes."""
    out = []
    for batch in sorted({r["batch"] for r in results}):
        here = [r for r in results if r["batch"] == batch and "env_steps_per_s" in r]
        base = next((r for r in here if r["engine"] == "clothsim"), None)
        peers = [r for r in here if r["engine"] != "clothsim"]
        if base is None or not peers:
            continue
        rate = base["env_steps_per_s"]
        whole = [r for r in peers if r["finite"] and whole_episodes(r)]
        valid = [r for r in whole if r["verdict"] == "valid"]  # a repeat cut short has not shown a valid episode
        if valid:
            best = max(valid, key=lambda r: r["env_steps_per_s"])
            out.append(f"batch {batch}: clothsim {rate / best['env_steps_per_s']:.1f}x the fastest valid Newton row "
                       f"({best['engine']}; its checks cover {episodes_covered(best)})")
            continue
        fastest = max(peers, key=lambda r: r["env_steps_per_s"])
        line = (f"batch {batch}: no Newton row passes clothsim's checks over whole episodes; clothsim "
                f"{rate / fastest['env_steps_per_s']:.1f}x the fastest Newton row ({fastest['engine']}: "
                f"{fastest['verdict']}{cut_short(fastest)})")
        if whole:
            close = min(whole, key=lambda r: r["shortfall"])
            line += (f", {rate / close['env_steps_per_s']:.1f}x the closest to valid over whole episodes "
                     f"({close['engine']}: {close['verdict']})")
        if not whole_episodes(base):  # `--steps` or a cut: clothsim's rate is over its first steps too
            line += f" (clothsim{cut_short(base)})"
        out.append(line)
    return "Ratio: " + ("; ".join(out) if out else "no batch has both engines") + "."


def newton_version() -> str:
    try:
        import newton

        return newton.__version__
    except ImportError:
        return "not installed"


FAIRNESS = f"""Where the comparison favours one side:
- clothsim (quality): it carries machinery built for exactly this problem, which no Newton solver has: long-range
  limits 2/4/8 edges apart, tethers to the pinch, a strain band before and after the contacts and the settle
  iterations at every control step's end. Its rate pays for them; Newton's rows are its solvers as shipped.
- clothsim (CPU rate): its CPU path is one launch per control step per thread (`kernels.control_step_serial`);
  Newton runs its GPU launch sequence on the CPU, where every Warp launch is a serial loop (hundreds per substep). On
  the GPU both are parallel launch sequences in a captured graph.
- Newton (stiffness): XPBD's springs are a Jacobi sum of full corrections (~12 per particle), which diverges above
  ~10-30 N/m at a 2 ms substep (clothsim: 1e8 N/m, coloured Gauss-Seidel), so its tuned rows are far softer
  cloths; VBD/Style3D's membrane is StVK, not clothsim's springs, and their bending is dihedral (energy-matched to
  clothsim's bend springs at a 90 degree fold, 0.4 N/rad; clothsim's distance-based bending has no linear term at
  small angles), so the same numbers are not the same cloth.
- Newton (self-contact): XPBD tests every particle pair within two radii, mesh neighbours included (no topological
  filter, rest spacing 0.00625 against a 0.006 contact distance); VBD tests vertex-triangle and edge-edge pairs
  (stronger than clothsim's particle pairs: its quality for its cost) and skips pairs closer in the rest shape
  than clothsim's rule (2 collision distances), not its default Python-built topological filter (~1.5 s a cloth).
- Neither: the ground is a position clamp in clothsim and soft contacts in Newton (a particle's sphere touches the
  ground; penetration is measured for the sphere); Newton has no air drag (clothsim 0.3 /s) nor clothsim's internal
  damping; VBD/Style3D use one friction for the ground and the cloth (0.75; clothsim 0.75 / 0.3); XPBD's particle
  grid spans every world, so Newton's worlds lie 0.75 m apart; both engines split a CPU batch over the same threads,
  one solver each, and copy every control step's positions of the quality episodes.
Metrics and verdict are clothsim's own (`clothsim.validity`), applied to both engines' frames alike, and the fold's: a
fold leaves its far side where it lay (fold drift: how far the vertex farthest in material from the pick moved by the
episode's end, in cloth sides, at most {MAX_FOLD_DRIFT})."""


def preamble(config: SimConfig) -> str:
    mapping = "\n".join(f"| {k} | {v} |" for k, v in newton_mapping(config).items())
    return f"""{TITLE}

`python -m bench.peers` (the method: bench/peers/__init__.py): the same 40 x 40 cloth, scripted episodes and 0.08 s control
step on clothsim and on Newton, timed in one run (each row once as it is built, later repeats interleaved); each
row's quality figures come from the same run.

| clothsim | Newton |
|---|---|
{mapping}

{FAIRNESS}"""

