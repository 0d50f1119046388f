"""Building a run's configuration: preset, then a config file, then explicit settings."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..config import RunConfig, apply_overrides, load_config_file, preset
from ..data.open import detect_layout


def build_config(data: Path, preset_name: str | None = None, config: Path | None = None, **settings: Any) -> RunConfig:
    """The preset (chosen from the data's layout unless named), then the YAML ``config`` file, then
    ``settings`` (dotted configuration fields -> values; None means not given), validated once."""
    if preset_name is None:
        preset_name = "scannet" if detect_layout(Path(data)) in ("scannet", "sens") else "tum"
    conf = preset(preset_name)
    if config is not None:
        conf = load_config_file(config, conf)
    return apply_overrides(conf, {k: v for k, v in settings.items() if v is not None})
