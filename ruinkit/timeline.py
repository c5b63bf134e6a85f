"""Years of abandonment mapped onto USD time codes.

The ruin plays ``years`` of decay in ``seconds`` of playback at ``fps`` frames (time codes)
per second: time code 0 is year 0, the last time code is the last year.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Timeline:
    years: float = 50.0
    seconds: float = 10.0
    fps: float = 24.0

    def __post_init__(self):
        for name in ("years", "seconds", "fps"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive number, not {value!r}")

    @property
    def start(self) -> float:
        return 0.0

    @property
    def end(self) -> float:
        """Last time code."""
        return float(round(self.seconds * self.fps, 6))

    @property
    def years_per_second(self) -> float:
        return self.years / self.seconds

    @property
    def years_per_frame(self) -> float:
        return self.years / self.end

    def timecode(self, year):
        """Time code of ``year`` (a float for a scalar, an array for an array)."""
        return _scale(year, self.end / self.years)

    def year(self, timecode):
        """Year shown at ``timecode`` (a float for a scalar, an array for an array)."""
        return _scale(timecode, self.years / self.end)

    def frames(self) -> np.ndarray:
        """Every whole time code from start to end."""
        return np.arange(0, int(np.floor(self.end)) + 1, dtype=float)

    def to_metadata(self) -> dict:
        return {"years": float(self.years), "seconds": float(self.seconds), "fps": float(self.fps),
                "yearsPerSecond": float(self.years_per_second)}

    @classmethod
    def from_stage(cls, stage) -> "Timeline":
        """The timeline a ruin was written with (from its root layer's metadata)."""
        data = dict(stage.GetRootLayer().customLayerData.get("ruinkit", {})).get("timeline")
        fps = stage.GetTimeCodesPerSecond() or 24.0
        if data:
            return cls(float(data["years"]), float(data["seconds"]), float(data.get("fps", fps)))
        end = stage.GetEndTimeCode() - stage.GetStartTimeCode()
        seconds = end / fps if end > 0 else 10.0
        return cls(years=seconds * 5.0, seconds=seconds, fps=fps)


def _scale(value, factor: float):
    if np.ndim(value):
        return np.asarray(value, dtype=float) * factor
    return float(value) * factor
