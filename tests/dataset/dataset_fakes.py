"""Helpers of the dataset tests: a tiny cloth, a fast fake simulator, small generation runs.

The fake simulator (fake_simulate, or FakeRunner in generation) honours the simulator's contract (each episode a function of (seed, episode_id, task) only,
grasped vertices moved exactly by the actions in float32, a validity flag with reasons) at a fraction of the cost,
so split / loader / stats tests stay fast; generation tests also run the real Warp simulator.
"""

from __future__ import annotations

import numpy as np

from clothsim.config import SimConfig
from clothsim.simulate import EpisodeBatch, PlannedBatch
from clothsim.template import grid_template

FRAMES = 12


def tiny_template():
    return grid_template(5, 4, 0.02)  # N = 20


def tiny_sim_config(frames: int = FRAMES) -> SimConfig:
    # Loose validity bounds so the (coarse, 4-substep) real simulator keeps every episode.
    return SimConfig(episode_frames=frames, substeps=4, max_strain=1e6, max_speed=1e6, max_penetration=1e6)


def fake_simulate(episode_ids, seed, template=None, config=SimConfig(), device="cpu", tasks=None,
                  reject=lambda episode_id: False):
    """Deterministic per (seed, id) episodes with exact grasp consistency; `reject(id)` marks invalid ones."""
    ids = np.asarray(episode_ids, dtype=np.int64)
    n, t = template.num_vertices, config.episode_frames
    tasks = ids % 3 if tasks is None else np.asarray(tasks, dtype=np.int64)
    pos = np.zeros((len(ids), t, n, 3), np.float32)
    act = np.zeros((len(ids), t - 1, 3), np.float32)
    mask = np.zeros((len(ids), n), bool)
    for b, e in enumerate(ids):
        rng = np.random.default_rng([seed, int(e), int(tasks[b])])
        mask[b, rng.choice(n, size=2, replace=False)] = True
        act[b] = rng.normal(0.0, 0.01, (t - 1, 3)).astype(np.float32)
        pos[b, 0] = template.rest_positions + rng.normal(0.0, 0.001, (n, 3)).astype(np.float32)
        for f in range(t - 1):
            free_step = rng.normal(0.0, 0.005, (n, 3)).astype(np.float32)
            pos[b, f + 1] = np.where(mask[b, :, None], pos[b, f] + act[b, f], pos[b, f] + free_step)
    valid = np.array([not reject(int(e)) for e in ids])
    reasons = ["" if v else f"fake rejection of episode {int(e)}" for v, e in zip(valid, ids, strict=True)]
    return EpisodeBatch(pos, act, mask, tasks, ids, valid, reasons, int(seed))


class FakeRunner:
    """clothsim.simulate.EpisodeRunner's interface (plan, launch, collect, seconds) over fake_simulate; episodes
    whose id `reject(id)` holds come back invalid. Plans are not needed: a PlannedBatch carries ids only."""

    reject = staticmethod(lambda episode_id: False)

    def __init__(self, template, config, device="cpu"):
        self.template, self.config = template, config
        self.seconds = {"launch": 0.0, "check": 0.0, "wait": 0.0}
        self._pending = None

    def plan(self, episode_ids, tasks, seed):
        return PlannedBatch([], np.asarray(episode_ids, np.int64), np.asarray(tasks, np.int64), int(seed))

    def launch(self, batch):
        assert self._pending is None, "one batch in flight"
        self._pending = batch

    def collect(self):
        batch, self._pending = self._pending, None
        return fake_simulate(batch.episode_ids, batch.seed, self.template, self.config, tasks=batch.tasks,
                             reject=self.reject)


def fake_runner(reject=lambda episode_id: False):
    """A FakeRunner class with this rejection rule (what the tests patch clothsim.simulate.EpisodeRunner with)."""
    return type("RejectingFakeRunner", (FakeRunner,), {"reject": staticmethod(reject)})


def generate_fake(out_dir, episodes: int, **kwargs) -> dict:
    from dataset.generate import generate

    kwargs.setdefault("shard_size", 8)
    kwargs.setdefault("batch", 5)
    return generate(out_dir, episodes, template=tiny_template(), sim_config=tiny_sim_config(), progress=False,
                    **kwargs)


def real_generate(out, episodes=6, **kw):
    """The real Warp simulator on the tiny cloth (seed 11, shards of 2)."""
    from dataset.generate import generate

    kw.setdefault("shard_size", 2)
    return generate(out, episodes, seed=11, template=tiny_template(), sim_config=tiny_sim_config(), progress=False,
                    **kw)


def read_raw_episodes(raw_dir):
    """Every episode of a raw directory, sorted by id, as an Episodes."""
    from clothsim.episodes import Episodes
    from dataset.raw import RawDataset
    from dataset.shards import read_episodes

    raw = RawDataset(raw_dir)
    parts = [read_episodes(raw.open_shard(k)) for k in raw.present_shards()]
    eps = Episodes.concat(parts)
    return eps.select(np.argsort(eps.episode_id))
