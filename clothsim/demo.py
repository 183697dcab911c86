"""`mpd sim demo`: simulate one scripted episode and render it to a GIF a person can watch.

The episode is (seed, episode_id=0, task): the same seed and task always give the same episode, and a different seed
a different placement, grasp corner, arc and speed (tasks.py randomizes each episode from SeedSequence([seed, id,
task])). The GIF's comment records the task, seed, episode id, template hash and the full sim config.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from clothsim.config import SimConfig
from clothsim.render import render_gif
from clothsim.simulate import simulate
from clothsim.tasks import TASK_NAMES, task_id
from clothsim.template import grid_template, load_template

DEMO_EPISODE_ID = 0


def run_demo(task: str, seed: int, out: str | os.PathLike, device: str = "cpu", mesh: str | os.PathLike | None = None,
             config: SimConfig = SimConfig()) -> Path:
    """Simulate episode 0 of `seed` with `task` forced, on `device`, and write it as a GIF to `out`.

    An episode the validity checks reject is still rendered (that is when one wants to look at it); the reason comes
    as a UserWarning so the command line shows it.
    """
    tid = task_id(task)
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    out = Path(out)
    if out.suffix.lower() != ".gif":
        raise ValueError(f"demo output {out} must end in .gif")
    template = grid_template() if mesh is None else load_template(mesh)
    episode = simulate([DEMO_EPISODE_ID], int(seed), template, config, device=device, tasks=[tid])
    metadata = {
        "task": TASK_NAMES[tid], "seed": int(seed), "episode_id": DEMO_EPISODE_ID, "device": device,
        "template": str(mesh) if mesh is not None else "grid 40x40", "template_hash": template.template_hash(),
        "valid": bool(episode.valid[0]), "reject_reason": episode.reject_reason[0], "sim_config": config.to_dict(),
    }
    path = render_gif([(f"{TASK_NAMES[tid]}  (seed {seed})", episode.positions[0])], template, episode.grasp_mask[0],
                      out, actions=episode.actions[0], frame_dt=config.frame_dt, metadata=metadata)
    if not episode.valid[0]:
        warnings.warn(f"episode rejected by the validity checks: {episode.reject_reason[0]} (rendered anyway)",
                      stacklevel=2)
    return path
