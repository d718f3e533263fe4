"""The stage configs of a run, from one params directory (the same files the nodes read)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from lapnav.config import config_to_dict, default_params_dir
from lapnav.pipeline import PipelineConfig
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.rectify import RectifyConfig

from ..node_params import load_stage_config

if TYPE_CHECKING:  # imported where loaded (lapnav.fusion imports torch)
    from lapnav.fusion.config import FusionConfig
    from lapnav.localization.config import LocalizationConfig


@dataclass
class RunConfigs:
    params_dir: Path
    pipeline: PipelineConfig
    rectify: RectifyConfig
    depth: DepthConfig
    fusion: FusionConfig
    localization: LocalizationConfig

    def as_dict(self) -> dict:
        stages = ("pipeline", "rectify", "depth", "fusion", "localization")
        return {"params_dir": str(self.params_dir), **{k: config_to_dict(getattr(self, k)) for k in stages}}


def load_run_configs(params_dir=None) -> RunConfigs:
    d = Path(params_dir) if params_dir else default_params_dir()
    return RunConfigs(
        d,
        load_stage_config("lapnav_pipeline", d),
        load_stage_config("rectify_node", d),
        load_stage_config("depth_node", d),
        load_stage_config("fusion_node", d),
        load_stage_config("localization_node", d),
    )
