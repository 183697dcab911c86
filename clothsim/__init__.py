"""clothsim: a batched Warp XPBD cloth simulator with three scripted manipulation tasks (SoftGym stand-in).

`simulate` and `EpisodeBatch` load Warp on first use, so the template, config and task tables (all the models and
their benchmarks need) import without it.
"""

from clothsim.config import SimConfig, TaskRanges
from clothsim.tasks import TASK_NAMES, task_id
from clothsim.template import Template, grid_template, load_template, save_template

__all__ = [
    "TASK_NAMES", "EpisodeBatch", "SimConfig", "TaskRanges", "Template", "grid_template", "load_template",
    "save_template", "simulate", "task_id",
]


def __getattr__(name: str):
    if name in ("simulate", "EpisodeBatch"):
        from clothsim.simulate import EpisodeBatch, simulate  # noqa: F401  (binds the submodule, then the names)

        globals().update(simulate=simulate, EpisodeBatch=EpisodeBatch)
        return globals()[name]
    raise AttributeError(f"module 'clothsim' has no attribute {name!r}")
