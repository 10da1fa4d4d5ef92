from dataclasses import dataclass, field

from lerobot.teleoperators.config import TeleoperatorConfig


@TeleoperatorConfig.register_subclass("densetact_rub")
@dataclass
class DenseTactRubConfig(TeleoperatorConfig):
    """The paper's grasp-and-rub trial. Angles in radians, motors in bus order (left proximal, left distal,
    right proximal, right distal); the commands it emits are in the gripper's degrees."""

    open_pose: list[float] = field(default_factory=lambda: [-0.9, 1.8, 0.9, -1.8])
    close_pose: list[float] = field(default_factory=lambda: [-0.35, 1.8, 0.35, -1.8])
    # Hold the open pose this long first, so every episode starts from the same pose and still image.
    settle_s: float = 1.0
    # Close the proximal joints toward `close_pose` in this many steps of `close_step_s`; the gripper stops
    # them earlier once its force threshold is reached.
    close_steps: int = 150
    close_step_s: float = 0.05
    # Both distal joints follow amplitude * sin(2 pi t / period) around their pose, for `rub_periods` periods.
    rub_amplitude: float = 0.12
    rub_period_s: float = 4.0
    rub_periods: int = 4
    # Then open back to `open_pose` over this long and hold it.
    release_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("open_pose", "close_pose"):
            if len(getattr(self, name)) != 4:
                raise ValueError(f"`{name}` needs 4 angles (rad), one per motor, got {getattr(self, name)}.")
        durations = (self.settle_s, self.close_step_s, self.rub_period_s, self.release_s)
        if min(durations) < 0 or self.close_steps < 1 or self.rub_periods < 0 or self.close_step_s <= 0:
            raise ValueError("Trial durations must be >= 0, with close_steps >= 1 and close_step_s > 0.")

    @property
    def close_s(self) -> float:
        return self.close_steps * self.close_step_s

    @property
    def rub_s(self) -> float:
        return self.rub_periods * self.rub_period_s

    @property
    def trial_s(self) -> float:
        """A whole trial; give `lerobot-record` at least this `--dataset.episode_time_s`."""
        return self.settle_s + self.close_s + self.rub_s + self.release_s
