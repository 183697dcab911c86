"""clothsim: a batched Warp XPBD cloth simulator with three scripted manipulation tasks (SoftGym stand-in).

The names below load on first use (PEP 562), so `import clothsim.template` or `clothsim.fileio` (what the models
and the trainer read) never imports Warp: training and evaluation run where Warp is not installed.
"""

from importlib import import_module

_EXPORTS = {
    "SimConfig": "clothsim.config", "TaskRanges": "clothsim.config",
    "EpisodeBatch": "clothsim.episodes", "Episodes": "clothsim.episodes",
    "simulate": "clothsim.simulate",
    "TASK_NAMES": "clothsim.tasks", "task_id": "clothsim.tasks",
    "Template": "clothsim.template", "grid_template": "clothsim.template", "load_template": "clothsim.template",
    "save_template": "clothsim.template",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'clothsim' has no attribute {name!r}")
    value = getattr(import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value
