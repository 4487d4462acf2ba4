"""Settings of the table robot: environment variables ``STEERPOSER_TABLE_ROBOT_*``."""
from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from spine.settings import CommonSettings

#: The project's scene files, read as plain JSON data (no sim code is imported).
SHIPPED_SCENES = Path(__file__).resolve().parents[2] / "services" / "sim" / "scenes"


class TableRobotSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STEERPOSER_TABLE_ROBOT_", extra="ignore")

    #: Where ``<scene>.json`` files are looked up (the project's scene format).
    scenes_dir: Path = SHIPPED_SCENES
    #: The scene a reset that names none sets up.
    default_scene: str = "snacks"
    #: The workspace box (world metres). The planner's grid is 100 voxels per axis.
    workspace_min: tuple[float, float, float] = (0.1, -0.5, 0.0)
    workspace_max: tuple[float, float, float] = (0.9, 0.5, 0.6)
    #: Where the grasp point rests after a reset (in front of the base, over the table).
    home: tuple[float, float, float] = (0.30, 0.0, 0.45)
    #: Waypoints farther than this from the base are out of reach (m).
    reach: float = Field(default=0.85, gt=0)
    #: Closing the gripper grasps an object when the grasp point is inside the object's
    #: box grown by this much (m).
    grasp_tolerance: float = Field(default=0.02, ge=0, le=0.1)
    #: The fingers open this far (m): a wider object, across the closing direction, slips.
    gripper_max_opening: float = Field(default=0.08, gt=0)
    #: Speed (m/s) of waypoints that give none; only used to report ``sim_seconds``.
    default_speed: float = Field(default=0.3, gt=0)

    @property
    def common(self) -> CommonSettings:
        return CommonSettings()
