"""The ``auto`` segmenter: per sample, the segmenter its content allows, and what each one needs.

A dataset may carry BEV query rasters, raw sensors, or both, and not every sample
the same. ``auto`` picks, per sample:

1. ``query`` when the sample has a ``query`` raster (no segmentation: the cheapest and,
   on the synthetic towns, the most accurate input);
2. ``fusion`` when it has ``sensors.lidar`` and ``sensors.cameras``;
3. ``lidar`` when it has ``sensors.lidar`` only;
4. ``camera`` when it has ``sensors.cameras`` only;

and fails with a clear message when it has none. :data:`NEEDS` and :func:`plan` say
what each built-in segmenter needs of a sample, so that ``eval`` can stop before any
work when the chosen segmenter cannot run on the data (``--preset fusion`` on a dataset
without sensors) and report which segmenter served how many samples.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

from ..errors import InputError
from ..raster import BEVRaster
from ..registry import register
from ..stages import CountsFrames, SensorInput

__all__ = ["AutoSegmenter", "NEEDS", "SENSOR_SEGMENTERS", "choose", "plan", "builds_from_sensors", "made_by"]


def _content(query: bool, sensors: Mapping | None) -> tuple[bool, bool, bool]:
    s = sensors or {}
    return bool(query), isinstance(s.get("lidar"), str), bool(s.get("cameras"))


#: built-in segmenter -> (what it needs, in words; test on (has query, has lidar, has cameras))
NEEDS: dict[str, tuple[str, Callable[[bool, bool, bool], bool]]] = {
    "query": ("a 'query' raster", lambda q, l, c: q),
    "lidar": ("sensors.lidar", lambda q, l, c: l),
    "camera": ("sensors.cameras", lambda q, l, c: c),
    "fusion": ("sensors.lidar and/or sensors.cameras", lambda q, l, c: l or c),
    "auto": ("a 'query' raster, sensors.lidar or sensors.cameras", lambda q, l, c: q or l or c),
}


#: the segmenters that build the BEV from a sample's sensors rather than take its query raster
SENSOR_SEGMENTERS = ("fusion", "lidar", "camera")


def builds_from_sensors(name: str, query: bool, sensors: Mapping | None) -> bool:
    """Whether segmenter ``name`` builds a sample's BEV (with or without a query raster and these
    ``sensors``) from the sensors."""
    return made_by(name, query, sensors) in SENSOR_SEGMENTERS


def made_by(name: str, query: bool, sensors: Mapping | None) -> str:
    """The segmenter that builds the BEV of a sample (with or without a query raster and these ``sensors``)
    under segmenter ``name``: ``auto``'s choice for it (``auto`` itself when it has none), else ``name``."""
    return (choose(query, sensors) or name) if name == "auto" else name


def choose(query: bool, sensors: Mapping | None) -> str | None:
    """The segmenter ``auto`` uses for a sample with (or without) a query raster and these
    ``sensors``; None when it carries nothing a segmenter can use."""
    q, lidar, cams = _content(query, sensors)
    if q:
        return "query"
    if lidar and cams:
        return "fusion"
    if lidar:
        return "lidar"
    if cams:
        return "camera"
    return None


def runs_on(name: str, query: bool, sensors: Mapping | None) -> bool:
    """Whether built-in segmenter ``name`` (one of :data:`NEEDS`) can make a BEV of inputs with (or without) a
    query raster and these ``sensors``."""
    return NEEDS[name][1](*_content(query, sensors))


def plan(name: str, samples: Sequence) -> tuple[dict[str, int], list, str]:
    """For segmenter ``name`` over dataset samples: ({segmenter used: samples}, the samples
    it cannot run on, what it needs in words). A segmenter this module does not know
    (a plugin) is assumed to serve every sample."""
    if name not in NEEDS:
        return {name: len(samples)}, [], "its inputs"
    counts: dict[str, int] = {}
    lacking = []
    for s in samples:
        if not runs_on(name, s.query is not None, s.sensors):
            lacking.append(s)
            continue
        used = choose(s.query is not None, s.sensors) if name == "auto" else name
        counts[used] = counts.get(used, 0) + 1
    return counts, lacking, NEEDS[name][0]


@register("segmenter", "auto")
class AutoSegmenter:
    """Per sample: the query raster if present, else lidar + cameras (fusion), else lidar."""

    @dataclass(frozen=True)
    class Config:
        """Options of the segmenters ``auto`` may hand a sample to (each as for that segmenter)."""

        fusion: dict[str, Any] = field(default_factory=dict)
        lidar: dict[str, Any] = field(default_factory=dict)
        camera: dict[str, Any] = field(default_factory=dict)

    def __init__(self, config: "AutoSegmenter.Config"):
        self.config = config
        self._stages: dict[str, Any] = {}
        for name in SENSOR_SEGMENTERS:
            if getattr(config, name):  # options given: check them now, not at the first sample
                self._stage(name)

    def _stage(self, name: str):
        if name not in self._stages:
            from ..registry import create

            self._stages[name] = create("segmenter", name, getattr(self.config, name, None) or {})
        return self._stages[name]

    @staticmethod
    def chosen(sample) -> str | None:
        """The segmenter used for a dataset sample (None: nothing usable)."""
        return choose(sample.query is not None, sample.sensors)

    def segment(self, inputs: SensorInput) -> BEVRaster:
        name = choose(inputs.query is not None, inputs.sensors)
        if name is None:
            raise InputError("the 'auto' segmenter needs a 'query' raster, sensors.lidar or sensors.cameras; "
                             "this sample has none", key="sensors")
        if name == "query":
            return inputs.query
        return self._stage(name).segment(inputs)

    def frames_fused(self, inputs: SensorInput) -> int:
        """Frames the chosen segmenter fused into the BEV (1 for the query raster: the localizer fuses
        its history)."""
        name = choose(inputs.query is not None, inputs.sensors)
        stage = self._stage(name) if name not in (None, "query") else None
        return stage.frames_fused(inputs) if isinstance(stage, CountsFrames) else 1
