"""Settings of the sim service (environment variables ``STEERPOSER_SIM_*``)."""
from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from spine.settings import CommonSettings


class SimSettings(BaseSettings):
    """Everything has a default that just works headless on a laptop.

    Fields are ``STEERPOSER_SIM_<FIELD>``; the data directory and the Zenoh endpoint
    come from :class:`CommonSettings` (``STEERPOSER_DATA_DIR``, ...), see :attr:`common`.
    """

    model_config = SettingsConfigDict(env_prefix="STEERPOSER_SIM_", extra="ignore")

    #: PyBullet GUI window instead of headless DIRECT mode.
    gui: bool = False
    #: Scene used when a reset names none (a file in services/sim/scenes/ or a path).
    default_scene: str = "snacks"
    #: List a reset's objects in a seed-dependent shuffled order (the same for the same
    #: seed and scene). False keeps the scene file's order, e.g. for debugging; object
    #: poses are the same either way.
    shuffle_order: bool = True
    camera_width: int = Field(default=160, ge=16, le=1024)
    camera_height: int = Field(default=120, ge=16, le=1024)
    #: Render the arm's links in camera images. Off by default in headless mode: the
    #: arm costs ~80 % of a frame's render time and perception ignores it anyway.
    cameras_see_arm: bool = False
    #: Voxels per axis of the workspace grid.
    voxels: int = Field(default=100, ge=8, le=400)
    #: The workspace box (world metres): table top to well above it, in front of the robot.
    workspace_min: tuple[float, float, float] = (0.1, -0.5, 0.0)
    workspace_max: tuple[float, float, float] = (0.9, 0.5, 0.6)
    #: Physics steps per simulated second; the controller runs every 4th step.
    physics_hz: int = Field(default=240, ge=60, le=2000)
    #: End-effector speed (m/s) for waypoints that give none.
    default_speed: float = Field(default=0.3, gt=0, le=2.0)
    #: A trajectory may take at most this much simulated time.
    max_trajectory_seconds: float = Field(default=60.0, gt=0, le=3600)
    #: Write a Rerun recording per episode under <data_dir>/recordings/.
    record: bool = True
    #: Also stream recordings to a Rerun gRPC server and open a web viewer (``--serve``).
    serve: bool = False
    #: Rerun web viewer port for ``--serve``.
    web_port: int = Field(default=9090, ge=1, le=65535)

    @property
    def common(self) -> CommonSettings:
        return CommonSettings()
