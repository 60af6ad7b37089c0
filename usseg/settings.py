"""Acquisition settings of the simulated scanner (the knobs a sonographer turns).

Ranges follow the paper (Section III-A): centre frequency 6.0-8.5 MHz (preset
7.6), dynamic range 70-95 dB (preset 88), plus depth, focus and gain. The
simulator accepts values outside the paper's ranges as long as they are
physical; :meth:`AcquisitionSettings.validate` rejects the unphysical ones with
a one-line message that says what to change.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from .errors import UssegError
from .geometry import ImageGeometry

PAPER_FREQUENCY_MHZ = (6.0, 8.5)
PAPER_DYNAMIC_RANGE_DB = (70.0, 95.0)


class SettingsError(UssegError, ValueError):
    """An acquisition or generator setting that cannot be simulated."""


@dataclass(frozen=True)
class AcquisitionSettings:
    frequency_mhz: float = 7.6
    dynamic_range_db: float = 88.0
    depth_mm: float = 40.0
    focus_mm: float = 20.0
    gain_db: float = 0.0
    # TGC slope; None compensates the nominal tissue attenuation at this frequency.
    tgc_slope_db_per_cm: float | None = None
    width_px: int = 256
    height_px: int = 256
    array_length_mm: float = 37.5
    eps0_mm: float = 0.0

    def validate(self) -> AcquisitionSettings:
        def bad(msg: str):
            raise SettingsError(msg)

        if not (0.5 <= self.frequency_mhz <= 30.0):
            bad(f"frequency_mhz={self.frequency_mhz}: must be between 0.5 and 30 MHz (paper range 6.0-8.5)")
        if not (self.dynamic_range_db > 0.0):
            bad(f"dynamic_range_db={self.dynamic_range_db}: must be > 0 dB (paper range 70-95)")
        if not (self.depth_mm > 0.0):
            bad(f"depth_mm={self.depth_mm}: imaging depth must be > 0 mm (paper: 40)")
        if not (0.0 < self.focus_mm <= self.depth_mm):
            bad(
                f"focus_mm={self.focus_mm}: the transmit focus must lie inside the image "
                f"(0 < focus <= depth_mm={self.depth_mm})"
            )
        if not (-60.0 <= self.gain_db <= 60.0):
            bad(f"gain_db={self.gain_db}: must be within -60..60 dB")
        # 60 dB/cm: what auto gives for 1 dB/cm/MHz tissue at the top frequency, 30 MHz
        if self.tgc_slope_db_per_cm is not None and not (0.0 <= self.tgc_slope_db_per_cm <= 60.0):
            bad(f"tgc_slope_db_per_cm={self.tgc_slope_db_per_cm}: must be within 0..60 dB/cm (or None for auto)")
        if self.width_px < 16 or self.height_px < 16:
            bad(f"image size {self.width_px}x{self.height_px}: must be at least 16x16 pixels")
        if not (self.array_length_mm > 0.0):
            bad(f"array_length_mm={self.array_length_mm}: must be > 0")
        return self

    def geometry(self) -> ImageGeometry:
        return ImageGeometry(
            width_px=self.width_px,
            height_px=self.height_px,
            array_length_mm=self.array_length_mm,
            depth_mm=self.depth_mm,
            eps0_mm=self.eps0_mm,
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> AcquisitionSettings:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise SettingsError(f"unknown acquisition setting(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)

    def with_(self, **changes: Any) -> AcquisitionSettings:
        return replace(self, **changes)
