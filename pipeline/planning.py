"""Model-predictive control of the gripper with any dynamics model: the cross-entropy method (CEM) over 5-step windows.

A goal is the final state of a held-out scripted episode. The planner is given that episode's first K = 3 frames,
its grasp and its goal state, never its scripted actions. Each planning step samples `candidates` action sequences of
`horizon_windows` windows (H = 5 control steps of 0.08 s each), evaluates them in one batch through the dynamics,
refits a Gaussian to the `elites` cheapest `iterations` times, and executes the cheapest sequence's first window in
clothsim (the ground truth), then plans again from the real state, until the episode's length.

Dynamics: `sim` steps clothsim itself from the real state (positions and velocities: `ClothSolver.reset` with
velocities), the oracle; the learned models (`gnn`, `meshpriordit`, `ddpm`) see only the last K real frames and roll
a candidate batch out as a window batch through pipeline.predictors and pipeline.rollout, exactly as evaluation does.

Objective, per candidate on its last predicted frame: mean vertex distance to the goal + `chamfer_weight` x the
symmetric Chamfer distance (both metres). The vertex term is what ranks folds; the Chamfer term is indifferent to
vertex labels, so a fold that lands mirrored (the right shape on the wrong vertices) is told apart from one that
lands the right shape, and the report gives both.

Action set, read off the scripted tasks (clothsim.tasks: minimum-jerk carries, arcs and lifts): each axis of a
per-step displacement within the range the scripted plans of this config span, its change from one step to the next
within theirs (smoothness), and the pinch kept above its starting height where that leaves room (the scripted paths
never go below it).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from dataset.windows import H_FUTURE, K_HIST
from pipeline.rollout import Predictor, rollout_batch

PLAN_DYNAMICS = ("sim", "gnn", "meshpriordit", "ddpm")
BASELINES = ("replay", "random")  # the goal episode's scripted actions (the reference), random actions in the set
BOUND_PLANS = 300  # scripted plans the action set is read from (plans only, nothing simulated)
MIN_STD_FRACTION = 0.02  # CEM's spread never collapses below this fraction of its initial spread


# ------------------------------------------------------------------------------------------------
#                                      Settings and the action set
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlanConfig:
    """The CEM's settings (`mpd plan`'s options) and the success threshold the report states."""

    candidates: int = 64           # action sequences per CEM iteration, evaluated as one batch
    iterations: int = 3            # CEM refits per planning step
    elites: int = 8                # cheapest candidates each refit uses
    horizon_windows: int = 2       # windows of H = 5 steps each candidate spans (cut at the episode's end)
    seed: int = 0                  # candidate sampling (numpy) and the models' own sampling (torch)
    chamfer_weight: float = 1.0    # objective = mean vertex distance + this x Chamfer distance (m)
    success_threshold: float = 0.02  # m: a plan succeeds when its final mean vertex distance is below this

    def validate(self) -> PlanConfig:
        for name in ("candidates", "iterations", "elites", "horizon_windows"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"plan {name} must be a positive integer, got {value!r}")
        if self.elites > self.candidates:
            raise ValueError(f"plan elites ({self.elites}) must not exceed candidates ({self.candidates})")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"plan seed must be a non-negative integer, got {self.seed!r}")
        if not (np.isfinite(self.chamfer_weight) and self.chamfer_weight >= 0):
            raise ValueError(f"plan chamfer_weight must be >= 0, got {self.chamfer_weight!r}")
        if not (np.isfinite(self.success_threshold) and self.success_threshold > 0):
            raise ValueError(f"plan success_threshold must be positive (m), got {self.success_threshold!r}")
        return self


@dataclass(frozen=True)
class ActionBounds:
    """The action set: per-axis box of one step's displacement and of its change from the step before (metres)."""

    low: np.ndarray         # (3,) m per control step
    high: np.ndarray        # (3,)
    max_change: np.ndarray  # (3,) m per control step, |a_t - a_{t-1}| per axis

    def to_dict(self) -> dict:
        return {k: np.asarray(v).round(6).tolist() for k, v in asdict(self).items()}


def scripted_action_bounds(template, sim_config, num_plans: int = BOUND_PLANS) -> ActionBounds:
    """The range of the scripted plans' actions and of their step-to-step changes (the gripper starts at rest, so
    the first action's change is from zero), over `num_plans` plans of the three tasks in turn."""
    from clothsim.tasks import TASK_NAMES, plan_episodes

    ids = np.arange(num_plans)
    plans = plan_episodes(template, sim_config, 0, ids, ids % len(TASK_NAMES))
    actions = np.stack([p.actions for p in plans]).astype(np.float64)             # (P, T-1, 3)
    change = np.abs(np.diff(actions, axis=1, prepend=0.0))                        # (P, T-1, 3)
    return ActionBounds(actions.min((0, 1)), actions.max((0, 1)), change.max((0, 1)))


def project_actions(samples: np.ndarray, previous: np.ndarray, bounds: ActionBounds, height: float,
                    floor: float) -> np.ndarray:
    """Candidates (C, L, 3) -> the nearest sequences (per step, per axis) in the action set, step by step from the
    last executed action `previous` (3,): each step inside the box and within `max_change` of the step before. The
    pinch, at `height` (m) now, is kept above `floor` where the box and smoothness leave room (they win: a pinch
    descending fast slows down as fast as it may)."""
    out = np.empty_like(samples)
    prev = np.broadcast_to(np.clip(previous, bounds.low, bounds.high), samples[:, 0].shape).copy()  # (C, 3)
    h = np.full(samples.shape[0], float(height))                                 # (C,) pinch height, m
    for t in range(samples.shape[1]):
        lo = np.maximum(bounds.low, prev - bounds.max_change)                     # (C, 3)
        hi = np.minimum(bounds.high, prev + bounds.max_change)
        lo[:, 1] = np.minimum(np.maximum(lo[:, 1], floor - h), hi[:, 1])
        prev = np.clip(samples[:, t], lo, hi)
        out[:, t] = prev
        h += prev[:, 1]
    return out


# ------------------------------------------------------------------------------------------------
#                                      Costs
# ------------------------------------------------------------------------------------------------

def vertex_distance(states: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """(C, N, 3), (N, 3) -> (C,) mean Euclidean distance of corresponding vertices (m)."""
    return (states - goal).norm(dim=-1).mean(-1)


def chamfer_distance(states: torch.Tensor, goal: torch.Tensor, chunk: int = 16) -> torch.Tensor:
    """(C, N, 3), (N, 3) -> (C,) symmetric Chamfer distance (m): the mean of both directions' mean nearest-point
    distance. Candidates in chunks, so the (chunk, N, N) distance table stays small at 1,600 vertices."""
    out = []
    for part in states.split(chunk):
        d = torch.cdist(part, goal.expand(part.shape[0], -1, -1))                # (c, N, N)
        out.append(0.5 * (d.min(dim=2).values.mean(-1) + d.min(dim=1).values.mean(-1)))
    return torch.cat(out)


# ------------------------------------------------------------------------------------------------
#                                      Ground truth and dynamics
# ------------------------------------------------------------------------------------------------

class ClothEnv:
    """One cloth in clothsim stepped by the executed actions: the ground truth every plan is scored on."""

    def __init__(self, template, sim_config, initial: np.ndarray, grasp_mask: np.ndarray):
        import warp as wp

        from clothsim.solver import ClothSolver

        self._wp = wp
        self.solver = ClothSolver(template, sim_config, 1)
        self.solver.reset(initial[None], grasp_mask[None])
        self.frames = [self.solver.positions()[0]]                                # [(N, 3)]
        self.actions: list[np.ndarray] = []                                       # [(3,)]

    def step(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, np.float32).reshape(1, 3)
        self.solver.set_action(self._wp.array(action, dtype=self._wp.vec3))
        self.solver.step()
        self.actions.append(action[0])
        self.frames.append(self.solver.positions()[0])
        return self.frames[-1]

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(1, N, 3) positions (m) and velocities (m/s): what `sim` dynamics branch from."""
        return self.solver.positions(), self.solver.velocities()


@dataclass
class PlanState:
    """What a planning step knows: the last K real frames, the grasp, the task, and (for `sim` only) the full
    simulator state."""

    hist: np.ndarray        # (K, N, 3) m
    grasp_mask: np.ndarray  # (N,) bool
    task: int
    sim_state: tuple[np.ndarray, np.ndarray] | None = None


class Dynamics(Protocol):
    def predict(self, state: PlanState, actions: np.ndarray) -> torch.Tensor:  # (C, L, 3) -> (C, L, N, 3)
        ...


class ModelDynamics:
    """A learned predictor: the candidates roll out as one window batch from the K observed frames."""

    def __init__(self, predictor: Predictor, device: torch.device | str = "cpu"):
        self.predictor, self.device = predictor, torch.device(device)

    def predict(self, state: PlanState, actions: np.ndarray) -> torch.Tensor:
        c, length = actions.shape[:2]
        dev = self.device
        observed = torch.as_tensor(state.hist, dtype=torch.float32, device=dev).expand(c, -1, -1, -1)  # (C, K, N, 3)
        # rollout_batch indexes actions by frame: frame K-1 is the last observed, so K-1 unused rows lead.
        padded = np.concatenate([np.zeros((c, K_HIST - 1, 3)), actions], axis=1)  # (C, K-1+L, 3)
        grasp = torch.as_tensor(state.grasp_mask, device=dev).expand(c, -1)       # (C, N)
        task = torch.full((c,), int(state.task), dtype=torch.int64, device=dev)
        episode = torch.arange(c, dtype=torch.int64, device=dev)
        return rollout_batch(self.predictor, observed, torch.as_tensor(padded, dtype=torch.float32, device=dev),
                             grasp, task, episode, 0, length)                     # (C, L, N, 3)


class SimDynamics:
    """clothsim as the model (the oracle): the candidates are C copies of the real state, stepped in one batch on
    `device` (a GPU's schedule follows the CPU's within ~0.3 mm, results/sim-devices.md; the ground truth, ClothEnv,
    stays on the CPU, bit-identical to the CPU-generated episodes)."""

    def __init__(self, template, sim_config, candidates: int, device: str = "cpu"):
        import warp as wp

        from clothsim.solver import ClothSolver

        self._wp = wp
        self.solver = ClothSolver(template, sim_config, candidates, device)

    def predict(self, state: PlanState, actions: np.ndarray) -> torch.Tensor:
        if state.sim_state is None:
            raise ValueError("sim dynamics need the simulator state")
        c = self.solver.batch
        if actions.shape[0] != c:
            raise ValueError(f"sim dynamics were built for {c} candidates, got {actions.shape[0]}")
        x, v = state.sim_state
        self.solver.reset(np.repeat(x, c, 0), np.repeat(state.grasp_mask[None], c, 0), np.repeat(v, c, 0))
        frames = []
        for t in range(actions.shape[1]):
            self.solver.set_action(self._wp.array(actions[:, t].astype(np.float32), dtype=self._wp.vec3,
                                                  device=self.solver.device))
            self.solver.step()
            frames.append(self.solver.positions())
        return torch.from_numpy(np.stack(frames, 1))                              # (C, L, N, 3)


# ------------------------------------------------------------------------------------------------
#                                      CEM planner
# ------------------------------------------------------------------------------------------------

@dataclass
class Goal:
    """A held-out scripted episode: what the planner is given (its first K frames, grasp, task and final state) and
    what only the replay baseline reads (its actions)."""

    episode_id: int
    task: int
    positions: np.ndarray   # (T, N, 3) m
    actions: np.ndarray     # (T-1, 3) m per step
    grasp_mask: np.ndarray  # (N,) bool

    @property
    def state(self) -> np.ndarray:
        return self.positions[-1]


@dataclass
class PlanResult:
    frames: np.ndarray                 # (T, N, 3) real
    actions: np.ndarray                # (T-1, 3) executed (the first K-1 are the episode's own history)
    predicted: np.ndarray | None       # (T-K, N, 3) what the dynamics predicted for each executed window
    step_seconds: list[float] = field(default_factory=list)


class CEMPlanner:
    def __init__(self, dynamics: Dynamics, bounds: ActionBounds, config: PlanConfig, device="cpu"):
        self.dynamics, self.bounds, self.config = dynamics, bounds, config.validate()
        self.rng = np.random.default_rng(config.seed)
        self.device = torch.device(device)
        self.init_std = (bounds.high - bounds.low) / 2                             # (3,) m per step

    def objective(self, states: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """(C, N, 3) -> (C,) m: mean vertex distance + chamfer_weight x Chamfer distance."""
        cost = vertex_distance(states, goal)
        if self.config.chamfer_weight:
            cost = cost + self.config.chamfer_weight * chamfer_distance(states, goal)
        return cost

    def plan(self, state: PlanState, goal: torch.Tensor, mean: np.ndarray, previous: np.ndarray,
             floor: float) -> tuple[np.ndarray, torch.Tensor]:
        """One planning step: the cheapest sequence found (L, 3) and its predicted states (L, N, 3)."""
        cfg, b = self.config, self.bounds
        height = float(state.hist[-1][state.grasp_mask, 1].mean())
        std = np.broadcast_to(self.init_std, mean.shape).copy()                   # (L, 3)
        best_cost, best, best_pred = np.inf, None, None
        for _ in range(cfg.iterations):
            samples = mean + std * self.rng.standard_normal((cfg.candidates, *mean.shape))  # (C, L, 3)
            samples[0] = mean  # the refit (or warm-started) mean is always a candidate
            samples = project_actions(samples, previous, b, height, floor)
            pred = self.dynamics.predict(state, samples).to(self.device)          # (C, L, N, 3)
            cost = self.objective(pred[:, -1], goal).cpu().numpy()                # (C,)
            order = np.argsort(cost, kind="stable")
            if cost[order[0]] < best_cost:
                best_cost, best, best_pred = cost[order[0]], samples[order[0]], pred[order[0]]
            elites = samples[order[: cfg.elites]]                                 # (E, L, 3)
            mean = elites.mean(0)
            std = np.maximum(elites.std(0), MIN_STD_FRACTION * self.init_std)
        if best is None:
            raise ValueError("the dynamics predicted no finite state for any candidate")
        return best, best_pred

    def run(self, goal: Goal, env: ClothEnv, num_frames: int, use_sim_state: bool) -> PlanResult:
        """Plan and execute window by window from frame K-1 to frame `num_frames` - 1."""
        goal_state = torch.as_tensor(goal.state, dtype=torch.float32, device=self.device)
        hist_floor = float(goal.positions[0][goal.grasp_mask, 1].mean())
        mean = np.zeros((0, 3))
        predicted, seconds = [], []
        t = K_HIST - 1
        while t < num_frames - 1:
            length = min(self.config.horizon_windows * H_FUTURE, num_frames - 1 - t)
            mean = np.concatenate([mean, np.zeros((length - len(mean), 3))])[:length]  # warm start: last plan, then hold
            frames = np.stack(env.frames[-K_HIST:])                               # (K, N, 3)
            previous = frames[-1][goal.grasp_mask].mean(0) - frames[-2][goal.grasp_mask].mean(0)  # last action, seen
            state = PlanState(frames, goal.grasp_mask, goal.task, env.state() if use_sim_state else None)
            start = time.perf_counter()
            best, best_pred = self.plan(state, goal_state, mean, previous, hist_floor)
            seconds.append(time.perf_counter() - start)
            for action in best[:H_FUTURE]:
                env.step(action)
            predicted.append(best_pred[:H_FUTURE].cpu().numpy())
            mean = best[H_FUTURE:]
            t += H_FUTURE
        return PlanResult(np.stack(env.frames), np.stack(env.actions), np.concatenate(predicted), seconds)


# ------------------------------------------------------------------------------------------------
#                                      Episodes: plans, baselines, scores
# ------------------------------------------------------------------------------------------------

def start_env(template, sim_config, goal: Goal) -> ClothEnv:
    """The goal episode's cloth in clothsim at frame K-1: its own first K-1 actions replayed (the frames the planner
    is given), checked against the episode's stored frames."""
    env = ClothEnv(template, sim_config, goal.positions[0], goal.grasp_mask)
    for action in goal.actions[: K_HIST - 1]:
        env.step(action)
    off = float(np.abs(np.stack(env.frames) - goal.positions[:K_HIST]).max())
    if off > 1e-3:
        raise ValueError(f"episode {goal.episode_id} does not replay in clothsim with this config (its first frames "
                         f"are {off:.2g} m off): was it simulated with another sim config or template?")
    return env


def random_actions(bounds: ActionBounds, goal: Goal, steps: int, rng: np.random.Generator) -> np.ndarray:
    """(steps, 3): one sequence drawn as the planner's first candidates are (zero mean, the initial spread),
    projected into the action set from the last action the observed frames show (as the planner sees it)."""
    m = goal.grasp_mask
    previous = goal.positions[K_HIST - 1][m].mean(0) - goal.positions[K_HIST - 2][m].mean(0)
    samples = rng.standard_normal((1, steps, 3)) * (bounds.high - bounds.low) / 2
    height = float(goal.positions[K_HIST - 1][goal.grasp_mask, 1].mean())
    floor = float(goal.positions[0][goal.grasp_mask, 1].mean())
    return project_actions(samples, previous, bounds, height, floor)[0]


def grasp_error(frames: np.ndarray, actions: np.ndarray, grasp_mask: np.ndarray) -> float:
    """Largest distance (m) of a grasped vertex from where the commanded action puts it, over every executed step
    (frames (T, N, 3), actions (T-1, 3)); clothsim pins the pinch, so it is exactly 0."""
    commanded = frames[:-1, grasp_mask] + actions[:, None].astype(np.float32)    # (T-1, G, 3)
    return float(np.abs(frames[1:, grasp_mask] - commanded).max())


def score(result: PlanResult, goal: Goal, config: PlanConfig) -> dict:
    final = torch.as_tensor(result.frames[-1][None])
    goal_state = torch.as_tensor(goal.state, dtype=torch.float32)
    distance = float(vertex_distance(final, goal_state)[0])
    row = {"final_distance": distance, "chamfer": float(chamfer_distance(final, goal_state)[0]),
           "success": distance < config.success_threshold,
           "grasp_error": grasp_error(result.frames, result.actions, goal.grasp_mask),
           "prediction_error": None, "step_seconds": None}
    if result.predicted is not None:
        real = torch.as_tensor(result.frames[K_HIST:])                            # (T-K, N, 3)
        row["prediction_error"] = float((torch.as_tensor(result.predicted) - real).norm(dim=-1).mean())
        row["step_seconds"] = float(np.mean(result.step_seconds))
    return row


def run_goal(goal: Goal, template, sim_config, methods: dict[str, Callable[[], Dynamics]], bounds: ActionBounds,
             config: PlanConfig, device="cpu") -> dict[str, dict]:
    """Every method's score on one goal: the baselines, then a plan with each dynamics (same seed for each)."""
    num_frames = goal.positions.shape[0]
    out = {}
    for name in BASELINES:
        env = start_env(template, sim_config, goal)
        steps = num_frames - K_HIST
        if name == "replay":
            actions = goal.actions[K_HIST - 1:]
        else:
            actions = random_actions(bounds, goal, steps, np.random.default_rng([config.seed, goal.episode_id]))
        for action in actions:
            env.step(action)
        out[name] = score(PlanResult(np.stack(env.frames), np.stack(env.actions), None), goal, config)
    for name, make in methods.items():
        torch.manual_seed(config.seed)
        planner = CEMPlanner(make(), bounds, config, device)
        env = start_env(template, sim_config, goal)
        out[name] = score(planner.run(goal, env, num_frames, use_sim_state=name == "sim"), goal, config)
    return out


# ------------------------------------------------------------------------------------------------
#                                      Summary and outputs
# ------------------------------------------------------------------------------------------------

def summarize(goals: Sequence[dict], task_names: Sequence[str]) -> dict:
    """Per task and method: goals, mean final distance and Chamfer (m), success rate, mean prediction error (m) and
    mean seconds per planning step (None for the baselines, which neither predict nor plan)."""
    out: dict = {}
    for task in task_names:
        rows = [g for g in goals if g["task"] == task]
        if not rows:
            continue
        out[task] = {}
        for method in rows[0]["methods"]:
            values = [r["methods"][method] for r in rows]

            def mean(key, values=values):
                xs = [v[key] for v in values if v[key] is not None]
                return float(np.mean(xs)) if xs else None

            out[task][method] = {"goals": len(values), "final_distance": mean("final_distance"),
                                 "chamfer": mean("chamfer"), "success_rate": mean("success"),
                                 "prediction_error": mean("prediction_error"), "step_seconds": mean("step_seconds"),
                                 "grasp_error": max(v["grasp_error"] for v in values)}
    return out


def markdown_tables(summary: dict, config: PlanConfig, labels: dict[str, str]) -> str:
    mm = lambda v: "-" if v is None else f"{1000 * v:.1f}"  # noqa: E731
    lines = [f"Success: final mean vertex distance to the goal below {1000 * config.success_threshold:g} mm. "
             f"Objective: mean vertex distance + {config.chamfer_weight:g} x Chamfer distance on the horizon's last "
             f"frame. CEM: {config.candidates} candidates x {config.iterations} iterations, {config.elites} elites, "
             f"horizon {config.horizon_windows} window(s) of {H_FUTURE} steps.", ""]
    for task, methods in summary.items():
        lines += [f"### {task}", "", "| method | goals | final distance (mm) | Chamfer (mm) | success | "
                  "prediction error (mm) | s / planning step |", "|---|---|---|---|---|---|---|"]
        for name, row in methods.items():
            seconds = "-" if row["step_seconds"] is None else f"{row['step_seconds']:.2f}"
            lines.append(f"| {labels.get(name, name)} | {row['goals']} | {mm(row['final_distance'])} | "
                         f"{mm(row['chamfer'])} | {100 * row['success_rate']:.0f} % | {mm(row['prediction_error'])} "
                         f"| {seconds} |")
        lines.append("")
    return "\n".join(lines)


def write_outputs(out_dir: Path, stem: str, record: dict, table: str) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / f"{stem}.json", out_dir / f"{stem}.md"
    json_path.write_text(json.dumps(record, indent=1, default=float) + "\n")
    md_path.write_text(table + "\n")
    return json_path, md_path


# ------------------------------------------------------------------------------------------------
#                                      `mpd plan`
# ------------------------------------------------------------------------------------------------

class PublishedModels:
    """Exported checkpoints in one folder (results/<config>/checkpoints/<kind>.pt, the published weights): each
    loaded once, refused when of another kind or template. There is no run directory to check their training data
    against, so goals come from episodes the dataset never held (`heldout_goals`)."""

    def __init__(self, folder: Path, graph, device):
        self.folder, self.graph, self.device = Path(folder), graph, device
        self._models: dict = {}

    def path(self, kind: str) -> Path:
        return self.folder / f"{kind}.pt"

    def get(self, kind: str):
        from pipeline.checkpoint import load_model_checkpoint
        from pipeline.training_stages import model_from_checkpoint

        if kind not in self._models:
            path = self.path(kind)
            if not path.is_file():
                raise FileNotFoundError(f"no {kind} checkpoint at {path}")
            ckpt = load_model_checkpoint(path, kind, self.graph.template_hash)
            self._models[kind] = model_from_checkpoint(ckpt, path, kind, self.graph, self.device)
        return self._models[kind]


def heldout_goals(template, sim_config, seed: int, first_id: int, per_task: int) -> list[Goal]:
    """`per_task` valid scripted episodes of each task with ids from `first_id` on (past the dataset's last id, so
    no model trained on it), simulated by clothsim as dataset generation simulates them."""
    from clothsim import simulate
    from clothsim.tasks import TASK_NAMES

    goals: list[Goal] = []
    for task in range(len(TASK_NAMES)):
        ids = first_id + len(TASK_NAMES) * np.arange(2 * per_task) + task  # twice as many: rejects are skipped
        batch = simulate(ids, seed, template, sim_config, tasks=task)
        rows = np.flatnonzero(batch.valid)[:per_task]
        goals += [Goal(int(batch.episode_id[r]), task, batch.positions[r], batch.actions[r], batch.grasp_mask[r])
                  for r in rows]
    return goals


def split_goals(ctx, split: str, per_task: int) -> list[Goal]:
    """`per_task` episodes of each task of a run's split (task-balanced, in split order)."""
    from clothsim.tasks import TASK_NAMES
    from pipeline.rollout import select_episodes

    rows = select_episodes(ctx.split_tasks(split), per_task * len(TASK_NAMES), len(TASK_NAMES))
    episodes = {k: v.cpu().numpy() for k, v in ctx.episodes(split, rows=rows).items()}
    return [Goal(int(episodes["episode"][i]), int(episodes["task"][i]), episodes["positions"][i],
                 episodes["actions"][i], episodes["grasp_mask"][i].astype(bool)) for i in range(len(rows))]


def plan_command(config: str, overrides: list[str], run_dir: Path | None, methods: Sequence[str] | None,
                 goals_per_task: int, split: str, plan_config: PlanConfig, gamma: float | None, lam: float | None,
                 nfe: int | None, sampler: str, out: Path | None, device: str | None,
                 checkpoints: Path | None = None, ddpm_steps: int | None = None) -> tuple[Path, Path]:
    """Plan towards `goals_per_task` held-out goals per task with each of `methods` (default: `sim` and every learned
    model there are checkpoints for); write JSON and markdown. Goals and models come from a run directory (its split,
    its checkpoints) or, with `checkpoints`, from that folder of exported checkpoints and fresh episodes past the
    config's dataset (`heldout_goals`)."""
    from clothsim.tasks import TASK_NAMES
    from models.flow import SOLVERS
    from models.graph import MeshGraph
    from pipeline.config import load_config, make_template
    from pipeline.context import open_run, require_checkpoints, resolve_device, trained_kinds
    from pipeline.evaluate import operating_points
    from pipeline.outputs import check_output_dir
    from pipeline.predictors import REQUIRED_CHECKPOINTS, MeshPriorDiTPredictor, build_predictor

    plan_config.validate()
    if goals_per_task < 1:
        raise ValueError(f"--goals must be >= 1 per task, got {goals_per_task}")
    if sampler not in SOLVERS:
        raise ValueError(f"unknown --sampler {sampler!r}; choose one of {', '.join(SOLVERS)}")
    for flag, value in (("--nfe", nfe), ("--ddpm-steps", ddpm_steps)):
        if value is not None and value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}")
    if checkpoints is None:
        ctx = open_run(config, overrides, run_dir, device)
        cfg, dev, template, graph, results_dir = ctx.cfg, ctx.device, ctx.template, None, ctx.results_dir
        kinds, models = trained_kinds(ctx.run_dir), ctx.models
        provenance = ctx.provenance()
        out = check_output_dir(results_dir / "planning" if out is None else out, "--out")
    else:
        checkpoints = Path(checkpoints)
        if not checkpoints.is_dir():
            raise FileNotFoundError(f"--checkpoints {checkpoints} is not a directory")
        if out is None:
            raise ValueError("--out is needed with --checkpoints (there is no run directory to write into)")
        out = check_output_dir(out, "--out")
        cfg = load_config(config, list(overrides))
        cfg.eval.validate()
        dev = resolve_device(device, cfg)
        template = make_template(cfg.template)
        graph = MeshGraph.from_template(template, dev)
        models = PublishedModels(checkpoints, graph, dev)
        kinds = {k for k in ("prior", "residual", "ddpm") if models.path(k).is_file()}
        results_dir = checkpoints.parent  # where the published sweep.json sits beside them
        provenance = {"config_name": cfg.name, "seed": cfg.seed, "checkpoints": str(checkpoints),
                      "device": str(dev), "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    if methods is None:
        methods = ["sim"] + [m for m in ("gnn", "meshpriordit", "ddpm") if set(REQUIRED_CHECKPOINTS[m]) <= kinds]
    for name in methods:
        if name not in PLAN_DYNAMICS:
            raise ValueError(f"unknown dynamics {name!r}; choose from {', '.join(PLAN_DYNAMICS)}")
        if name == "sim":
            continue
        if checkpoints is None:
            require_checkpoints(ctx.run_dir, name)
        elif not set(REQUIRED_CHECKPOINTS[name]) <= kinds:
            raise FileNotFoundError(f"dynamics {name!r} needs {' and '.join(REQUIRED_CHECKPOINTS[name])} checkpoints "
                                    f"in {checkpoints}")
    if "meshpriordit" in methods:
        points = operating_points(results_dir, cfg.eval)["balanced"]
        gamma = points["gamma"] if gamma is None else gamma
        lam = points["lambda"] if lam is None else lam
    nfe = cfg.eval.residual_steps if nfe is None else nfe
    ddpm_steps = cfg.eval.ddpm_steps if ddpm_steps is None else ddpm_steps

    sim_config = cfg.sim
    factories: dict[str, Callable[[], Dynamics]] = {}
    for name in methods:
        if name == "sim":
            sim_device = str(dev) if dev.type == "cuda" else "cpu"
            factories[name] = lambda d=sim_device: SimDynamics(template, sim_config, plan_config.candidates, d)
            continue
        graph = ctx.graph if checkpoints is None else graph
        if name == "meshpriordit":
            predictor = MeshPriorDiTPredictor(models.get("prior"), models.get("residual"), graph, gamma, lam, nfe,
                                              sampler)
        else:
            predictor = build_predictor(name, models, graph, ddpm_steps=ddpm_steps)
        factories[name] = lambda predictor=predictor: ModelDynamics(predictor, dev)

    if checkpoints is None:
        goal_list, goal_source = split_goals(ctx, split, goals_per_task), f"the run's {split} split"
    else:
        first = cfg.generate.episodes
        goal_list = heldout_goals(template, sim_config, cfg.generate.seed, first, goals_per_task)
        goal_source = f"episodes {first}+ of seed {cfg.generate.seed} (past the {first}-episode dataset)"
    bounds = scripted_action_bounds(template, sim_config)
    goals = []
    for goal in goal_list:
        scores = run_goal(goal, template, sim_config, factories, bounds, plan_config, dev)
        goals.append({"episode_id": goal.episode_id, "task": TASK_NAMES[goal.task], "methods": scores})
    labels = {"replay": "replay (scripted actions)", "random": "random actions", "sim": "CEM + sim (oracle)",
              "gnn": "CEM + GNN-Only", "ddpm": f"CEM + DiT-DDPM ({ddpm_steps} steps)",
              "meshpriordit": f"CEM + MeshPriorDiT (gamma={gamma}, lambda={lam}, NFE {nfe}, {sampler})"}
    summary = summarize(goals, TASK_NAMES)
    record = {"goals_from": goal_source, "plan_config": asdict(plan_config),
              "success_threshold_m": plan_config.success_threshold,
              "objective": f"mean vertex distance + {plan_config.chamfer_weight:g} x Chamfer distance (m) on each "
                           "candidate's last predicted frame",
              "units": "distances in metres, step_seconds in seconds (all candidates, all CEM iterations, one window)",
              "action_bounds": bounds.to_dict(), "methods": {m: labels[m] for m in (*BASELINES, *methods)},
              "meshpriordit": {"gamma": gamma, "lambda": lam, "nfe": nfe, "sampler": sampler}
              if "meshpriordit" in methods else None, "ddpm_steps": ddpm_steps if "ddpm" in methods else None,
              "summary": summary, "goals": goals, **provenance}
    stem = f"plan_{split}" if checkpoints is None else "plan_heldout"
    return write_outputs(out, stem, record, markdown_tables(summary, plan_config, labels))
