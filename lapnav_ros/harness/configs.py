"""The stage configs of a run, from one params directory (the same files the nodes read)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lapnav.config import config_to_dict, default_params_dir, load_config
from lapnav.pipeline import PipelineConfig
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.rectify import RectifyConfig


@dataclass
class RunConfigs:
    params_dir: Path
    pipeline: PipelineConfig
    rectify: object
    depth: DepthConfig
    fusion: object
    localization: object

    def as_dict(self) -> dict:
        return {"params_dir": str(self.params_dir), "pipeline": config_to_dict(self.pipeline),
                "rectify": config_to_dict(self.rectify), "depth": config_to_dict(self.depth), "fusion": config_to_dict(self.fusion),
                "localization": config_to_dict(self.localization)}


def load_run_configs(params_dir=None) -> RunConfigs:
    from lapnav.fusion import FusionConfig
    from lapnav.localization import LocalizationConfig
    d = Path(params_dir) if params_dir else default_params_dir()
    return RunConfigs(
        d,
        load_config(PipelineConfig, "pipeline.yaml", "lapnav_pipeline", d),
        load_config(RectifyConfig, "rectify.yaml", "rectify_node", d),
        load_config(DepthConfig, "depth.yaml", "depth_node", d),
        load_config(FusionConfig, "fusion.yaml", "fusion_node", d),
        load_config(LocalizationConfig, "localization.yaml", "localization_node", d),
    )
