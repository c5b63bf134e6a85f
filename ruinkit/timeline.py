"""Years of abandonment mapped onto USD time codes.

The ruin plays ``years`` of decay in ``seconds`` of playback at ``fps`` frames (time codes)
per second: time code 0 is year 0, the last time code is the last year.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Bounds of what a timeline may ask for (docs/limits.md). Beyond them ``Timeline`` refuses
#: with a message: a million frames per second or a billion time codes would only hang.
MAX_YEARS = 1000.0
MAX_FPS = 1000.0
MAX_TIMECODES = 20_000


@dataclass(frozen=True)
class Timeline:
    years: float = 50.0
    seconds: float = 10.0
    fps: float = 24.0

    def __post_init__(self):
        for name in ("years", "seconds", "fps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                raise ValueError(f"{name} must be a number, not {value!r}")
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive number, not {value!r}")
        if self.years > MAX_YEARS:
            raise ValueError(f"years must be at most {MAX_YEARS:g}, not {self.years:g}")
        if self.fps > MAX_FPS:
            raise ValueError(f"fps must be at most {MAX_FPS:g}, not {self.fps:g}")
        frames = self.seconds * self.fps
        if frames < 1:
            raise ValueError(f"{self.seconds:g} seconds at {self.fps:g} fps is less than one frame; "
                             "give at least 1/fps seconds")
        if frames > MAX_TIMECODES:
            raise ValueError(f"{self.seconds:g} seconds at {self.fps:g} fps is {frames:.0f} time codes; "
                             f"ruinkit writes at most {MAX_TIMECODES} (lower --seconds or --fps)")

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
        try:
            if data:
                data = dict(data)
                return cls(float(data["years"]), float(data["seconds"]), float(data.get("fps", fps)))
            end = stage.GetEndTimeCode() - stage.GetStartTimeCode()
            seconds = end / fps if end > 0 else 10.0
            return cls(years=min(seconds * 5.0, MAX_YEARS), seconds=seconds, fps=fps)
        except (ValueError, TypeError, KeyError) as exc:
            from ruinkit.errors import RuinkitError

            where = stage.GetRootLayer().identifier
            raise RuinkitError(f"{where}: its time range cannot be shown ({exc})") from None

def _scale(value, factor: float):
    if np.ndim(value):
        return np.asarray(value, dtype=float) * factor
    return float(value) * factor
