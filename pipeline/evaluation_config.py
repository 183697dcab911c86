"""`EvalConfig`: how trained models are rolled out, scored, swept and reported.

Composed by `pipeline.config.ExperimentConfig.eval`. Only JSON/TOML-friendly fields so `dataclasses.asdict` works.
"""

from __future__ import annotations

from dataclasses import dataclass

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class EvalConfig:
    # --- evaluation (Table 1, Figure 3) ---------------------------------------------------------------
    split: str = "test"                              # split `mpd run` evaluates on
    horizons: tuple[int, ...] = (5, 15, 20, 35)      # reported rollout lengths, multiples of H
    max_episodes: int = 0                            # 0 = every episode of the split; else task-balanced subset
    batch_size: int = 64                             # episodes rolled out together on the device
    start_frame: int = 0                             # first observed frame of every rollout
    residual_steps: int = 50                         # Heun steps of the Residual DiT (NFE = 2x)
    ddpm_steps: int = 100                            # reverse-diffusion steps of the DiT-DDPM baseline
    # Sampling seeds of the generative rows (MeshPriorDiT, DiT-DDPM): each is rolled out once per seed and reports
    # the mean over seeds and the between-seed spread. Empty = the experiment seed alone.
    sampling_seeds: tuple[int, ...] = ()
    # --- gamma-lambda sweep (Figure 5) -----------------------------------------------------------------
    sweep_split: str = "val"                         # operating points are chosen on validation only
    sweep_horizon: int = 15
    sweep_max_episodes: int = 0
    gammas: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    lambdas: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
    # Balanced = argmin  w * Global/Global_prior + (1 - w) * Edge/Edge_prior  over the grid, where *_prior are the
    # gamma = 0 (GNN-Only) values: both errors become "fraction of the prior's error" and are weighed equally.
    balanced_global_weight: float = 0.5
    # Operating points used when no sweep has been run (the paper's validation choices).
    balanced_gamma: float = 0.5
    balanced_lambda: float = 0.8
    minmse_gamma: float = 1.0
    minmse_lambda: float = 0.8
    # --- accuracy against sampling cost (pipeline/nfe.py; beyond the paper) --------------------------
    nfe_max_episodes: int = 0                        # episodes of the NFE study; 0 = no study in `mpd run`
    nfe_grid: tuple[int, ...] = (2, 4, 10, 20, 50, 100)
    # --- report figures (Figures 2 and 4) -------------------------------------------------------------
    figure_episodes_per_task: int = 1
    snapshots: int = 6
    export_format: str = "obj"                       # `mpd rollout --export`: obj | ply

    def validate(self) -> None:
        for name in ("split", "sweep_split"):
            if getattr(self, name) not in SPLITS:
                raise ValueError(f"eval.{name} must be one of {', '.join(SPLITS)}, got {getattr(self, name)!r}")
        if self.sweep_split != "val":  # the operating points the evaluation then uses on test
            raise ValueError(f"eval.sweep_split must be val (operating points are chosen on validation only), got "
                             f"{self.sweep_split!r}")
        if not self.horizons or any(h <= 0 for h in self.horizons) or list(self.horizons) != sorted(set(self.horizons)):
            raise ValueError(f"eval.horizons must be increasing positive integers, got {self.horizons}")
        if not self.nfe_grid or any(n < 1 for n in self.nfe_grid):
            raise ValueError(f"eval.nfe_grid must hold positive NFE counts, got {self.nfe_grid}")
        if len(set(self.sampling_seeds)) != len(self.sampling_seeds) or any(s < 0 for s in self.sampling_seeds):
            raise ValueError(f"eval.sampling_seeds must be distinct seeds >= 0, got {list(self.sampling_seeds)}")
        for name in ("max_episodes", "sweep_max_episodes", "start_frame", "nfe_max_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"eval.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("batch_size", "residual_steps", "ddpm_steps", "sweep_horizon", "snapshots"):
            if getattr(self, name) < 1:
                raise ValueError(f"eval.{name} must be >= 1, got {getattr(self, name)}")
        if self.figure_episodes_per_task < 0:
            raise ValueError(f"eval.figure_episodes_per_task must be >= 0, got {self.figure_episodes_per_task}")
        if not self.gammas or not self.lambdas:
            raise ValueError("eval.gammas and eval.lambdas must not be empty")
        if 0.0 not in self.gammas:
            raise ValueError("eval.gammas must contain 0 (the GNN-Only reference of the Balanced rule)")
        if not 0.0 <= self.balanced_global_weight <= 1.0:
            raise ValueError(f"eval.balanced_global_weight must be in [0, 1], got {self.balanced_global_weight}")
        if self.export_format not in ("obj", "ply"):
            raise ValueError(f"eval.export_format must be obj or ply, got {self.export_format!r}")
