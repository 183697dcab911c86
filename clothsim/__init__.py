"""clothsim: a batched Warp XPBD cloth simulator with three scripted manipulation tasks (SoftGym stand-in).

The names below load on first use, so `import clothsim.template` or `clothsim.fileio` (what the models and the
trainer read) never imports Warp: training and evaluation run where Warp is not installed. `clothsim.simulate` is
the function, as with eager imports, although a submodule of that name exists.
"""

import sys
import types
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


class _Package(types.ModuleType):
    """The package's module: exported names resolve on first access; an exported name keeps its value when the
    import system binds a submodule of the same name onto the package (`simulate`)."""

    def __getattr__(self, name: str):
        if name not in _EXPORTS:
            raise AttributeError(f"module 'clothsim' has no attribute {name!r}")
        value = getattr(import_module(_EXPORTS[name]), name)
        super().__setattr__(name, value)
        return value

    def __setattr__(self, name: str, value) -> None:
        if name in _EXPORTS and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
