"""clothsim: a batched Warp XPBD cloth simulator with three scripted manipulation tasks (SoftGym stand-in)."""

from clothsim.config import SimConfig, TaskRanges
from clothsim.episodes import EpisodeBatch, Episodes
from clothsim.simulate import simulate
from clothsim.tasks import TASK_NAMES, task_id
from clothsim.template import Template, grid_template, load_template, save_template

__all__ = [
    "TASK_NAMES", "EpisodeBatch", "Episodes", "SimConfig", "TaskRanges", "Template", "grid_template", "load_template",
    "save_template", "simulate", "task_id",
]
