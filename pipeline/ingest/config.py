"""The ``ingest`` section of params.yaml."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.config import check_range


@dataclass(frozen=True)
class IngestConfig:
    fps: float = 10.0
    n_test_episodes: int = 40  # held-out test pool: the last episodes
    n_val_episodes: int = 40  # validation pool just before the test pool (0: select on training goals)
    min_train_episodes: int = 2
    max_state_gap_s: float = 0.5
    min_episode_frames: int = 10
    max_camera_age_s: float = 0.15
    interp_tol_s: float = 0.01
    require_camera: bool = True

    def validate(self, prefix: str) -> None:
        check_range(self.fps, f"{prefix}.fps", lo=0.1, hi=1000.0)
        check_range(self.n_test_episodes, f"{prefix}.n_test_episodes", lo=0, hi=100_000)  # collect.n_episodes' bound
        check_range(self.n_val_episodes, f"{prefix}.n_val_episodes", lo=0, hi=100_000)
        check_range(self.min_train_episodes, f"{prefix}.min_train_episodes", lo=1, hi=100_000)
        check_range(self.max_state_gap_s, f"{prefix}.max_state_gap_s", lo=0.0)
        check_range(self.min_episode_frames, f"{prefix}.min_episode_frames", lo=2, hi=1_000_000)
        check_range(self.max_camera_age_s, f"{prefix}.max_camera_age_s", lo=0.0)
        check_range(self.interp_tol_s, f"{prefix}.interp_tol_s", lo=0.0)
