"""Scan plans shared by the benchmarks."""

from __future__ import annotations

from scant_core.config import ScanConfig


def grid_config(views_x: int, views_y: int, slices: int, width: int, height: int, name: str = "bench") -> ScanConfig:
    """X levels over -30..30 deg, Y a full turn, Z slices over -62..-38 mm, at width x height."""
    cfg = ScanConfig(project_name=name)
    cfg.camera.width_px, cfg.camera.height_px = width, height
    cfg.camera.sensor_height_mm = cfg.camera.sensor_width_mm * height / width
    cfg.camera.gamma = 0.6
    cfg.camera.exposure_us = 30000.0
    x_step = 60.0 / max(views_x - 1, 1)
    cfg.scan.x = {"min_deg": -30.0, "max_deg": -30.0 + x_step * (views_x - 1), "step_deg": x_step}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 360.0 / views_y}
    cfg.scan.z = {"min_mm": -62.0, "max_mm": -38.0, "step_mm": 24.0 / (slices - 1)}
    return ScanConfig.model_validate(cfg.model_dump())
