"""The raw dataset directory written by `generate`, and the plan that maps episode slots to ids and shards.

    DIR/manifest.json            generation parameters (+ sim config, template hash, versions), refreshed summary
    DIR/template.npz             the cloth template, stored once
    DIR/shards/shard-XXXXX.zarr  complete episode groups (dataset.shards), visible only once finished

Episode slots 0..episodes-1 are cut into shards of `shard_size` consecutive slots. Slot s has task
tasks[s % len(tasks)]; its first simulation is episode id s, a rejected one is retried as id s + a * id_stride
(attempt a), where id_stride is a multiple of len(tasks) >= episodes, so ids never collide, every id keeps
task = tasks[id % len(tasks)], and each slot's outcome depends only on (seed, slot) - never on batching, workers or
which job ran it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import zarr

from clothsim.fileio import read_json
from dataset.shards import open_episode_group

RAW_FORMAT = "meshpriordit-raw"
RAW_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
TEMPLATE = "template.npz"
SHARDS_DIR = "shards"
SHARD_KIND = "raw-shard"


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.zarr"


# ------------------------------------------------------------------------------------------------
#                                      Slot plan
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EpisodePlan:
    episodes: int
    shard_size: int
    tasks: tuple[int, ...]
    max_attempts: int

    @property
    def num_shards(self) -> int:
        return math.ceil(self.episodes / self.shard_size)

    @property
    def id_stride(self) -> int:
        n = len(self.tasks)
        return math.ceil(self.episodes / n) * n

    def shard_slots(self, shard: int) -> range:
        return range(shard * self.shard_size, min((shard + 1) * self.shard_size, self.episodes))

    def episode_id(self, slot: int, attempt: int) -> int:
        return slot + attempt * self.id_stride

    def slot_of(self, episode_id: int) -> int:
        return episode_id % self.id_stride

    def task_of(self, slot_or_id: int) -> int:
        return self.tasks[slot_or_id % len(self.tasks)]

    def shards_of_job(self, shard_index: int, num_shards: int) -> list[int]:
        """The shards job `shard_index` of `num_shards` owns (round-robin, so every job gets a fair part)."""
        return [k for k in range(self.num_shards) if k % num_shards == shard_index]


# ------------------------------------------------------------------------------------------------
#                                      Reading a raw directory
# ------------------------------------------------------------------------------------------------

class RawDataset:
    """A raw directory opened read-only: manifest, template (hash-checked) and shard access."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path} does not exist")
        if not self.path.is_dir():
            raise ValueError(f"{self.path} is not a directory")
        if not (self.path / MANIFEST).is_file():
            raise ValueError(f"{self.path} is not a raw dataset directory (no {MANIFEST}); write one with "
                             f"`mpd generate`")
        self.manifest = read_json(self.path / MANIFEST, "raw dataset manifest")
        if self.manifest.get("format") != RAW_FORMAT:
            raise ValueError(f"{self.path / MANIFEST} is not a MeshPriorDiT raw manifest")
        if self.manifest.get("format_version") != RAW_FORMAT_VERSION:
            raise ValueError(f"{self.path} has raw format version {self.manifest.get('format_version')}, this "
                             f"code reads {RAW_FORMAT_VERSION}; regenerate it")
        self.params = self.manifest["params"]
        self.template_hash = self.params["template_hash"]
        self.plan = EpisodePlan(episodes=self.params["episodes"], shard_size=self.params["shard_size"],
                                tasks=tuple(self.params["tasks"]), max_attempts=self.params["max_attempts"])
        self.shards_dir = self.path / SHARDS_DIR

    def load_template(self):
        from clothsim.template import Template

        template = Template.from_npz(self.path / TEMPLATE)
        if template.template_hash() != self.template_hash:
            raise ValueError(f"{self.path / TEMPLATE} does not match the manifest's template hash")
        return template

    def shard_path(self, shard: int) -> Path:
        return self.shards_dir / shard_name(shard)

    def present_shards(self) -> list[int]:
        return [k for k in range(self.plan.num_shards) if self.shard_path(k).exists()]

    def missing_shards(self) -> list[int]:
        return [k for k in range(self.plan.num_shards) if not self.shard_path(k).exists()]

    def require_complete(self) -> None:
        missing = self.missing_shards()
        if missing:
            raise ValueError(f"{self.path} is incomplete: {len(missing)} of {self.plan.num_shards} shards missing "
                             f"(first: {shard_name(missing[0])}); rerun `mpd generate` to finish it")

    def open_shard(self, shard: int) -> zarr.Group:
        group = open_episode_group(self.shard_path(shard), template_hash=self.template_hash, kind=SHARD_KIND)
        if group.attrs.get("generation_key") != self.manifest["generation_key"]:
            raise ValueError(f"{self.shard_path(shard)} was generated with other parameters than {self.path}")
        return group
