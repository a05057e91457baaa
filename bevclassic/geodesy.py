"""WGS84 latitude/longitude <-> one local metric map frame (x east, y north, metres), on pyproj.

Every map source that comes in degrees (Lanelet2, OpenStreetMap, lon/lat GeoJSON) is
projected here, so the frames of all of them mean the same thing and can be undone.

The projection of a map is chosen once from its extent (:func:`projection_for`):

* **UTM** (the default): the zone of the centre longitude (the Norway/Svalbard zone
  exceptions included, as PROJ's EPSG zones define them), WGS84, EPSG 326zz north / 327zz
  south. This is what Lanelet2's ``UtmProjector`` uses, so positions agree with Lanelet2
  tools to the millimetre. Coordinates are the UTM easting/northing minus a whole-kilometre
  offset near the map centre (``offset_m``), so map coordinates stay small (a few km) and
  exact in float32 code paths, and adding the offset back gives true UTM.
* **Local transverse Mercator** (scale 1 on a central meridian through the map centre):
  chosen when the map reaches more than 3 degrees of longitude beyond its UTM zone, or
  lies beyond 84 deg N / 80 deg S where UTM is not defined; or asked for with
  ``kind="tmerc"``.

UTM's scale factor is 0.9996 on the central meridian and grows to about 1.0010 at the
zone edge, so a map metre is the ground metre within 0.1 % (0.1 m over a 100 m query);
a local transverse Mercator is scale 1 at the map centre.

The frame is named by :attr:`Projection.name` (``utm32N-(456000,5428000)`` or
``tmerc(49.0064676,8.4353548)``) and fully described by :meth:`Projection.to_json`
(written as ``projection`` into map sidecars; :meth:`Projection.from_json` reads it
back, so any map coordinate can be turned back into latitude/longitude).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

__all__ = ["Projection", "projection_for", "utm_zone", "looks_like_lonlat"]

#: how far (degrees of longitude) a map may reach beyond its UTM zone before a local
#: transverse Mercator is used instead (UTM scale error there ~ 0.15 %)
_ZONE_SLACK_DEG = 3.0


def utm_zone(lat: float, lon: float) -> tuple[int, str]:
    """(zone number 1..60, "N" or "S") of a point, with the Norway (32V) and Svalbard
    (31X-37X) exceptions."""
    lon = (float(lon) + 180.0) % 360.0 - 180.0
    zone = int((lon + 180.0) // 6.0) + 1
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    elif 72.0 <= lat < 84.0 and 0.0 <= lon < 42.0:
        zone = 31 if lon < 9 else 33 if lon < 21 else 35 if lon < 33 else 37
    return min(zone, 60), ("N" if lat >= 0 else "S")


@dataclass(frozen=True)
class Projection:
    """A map frame defined from WGS84: UTM minus an offset, or a local transverse Mercator.

    Attributes
    ----------
    kind : "utm" or "tmerc"
    zone, hemisphere : the UTM zone (``kind="utm"``)
    lat0, lon0 : the tangent point of a local transverse Mercator (``kind="tmerc"``)
    offset_m : (east, north) metres subtracted from the projected coordinates (UTM: whole
        kilometres near the map centre; tmerc: (0, 0), the origin is the tangent point)
    """

    kind: str
    zone: int = 0
    hemisphere: str = "N"
    lat0: float = 0.0
    lon0: float = 0.0
    offset_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        if self.kind not in ("utm", "tmerc"):
            raise ValueError(f"projection kind must be 'utm' or 'tmerc', got {self.kind!r}")
        if self.kind == "utm" and not (1 <= int(self.zone) <= 60 and self.hemisphere in ("N", "S")):
            raise ValueError(f"bad UTM zone {self.zone}{self.hemisphere}")
        if not all(math.isfinite(v) for v in (self.lat0, self.lon0, *self.offset_m)):
            raise ValueError("projection parameters must be finite")
        object.__setattr__(self, "offset_m", tuple(float(v) for v in self.offset_m))

    # -- the CRS -------------------------------------------------------------------------
    @property
    def crs(self) -> str:
        """The projected CRS as pyproj input (an EPSG code or a PROJ string)."""
        if self.kind == "utm":
            return f"EPSG:{(32600 if self.hemisphere == 'N' else 32700) + int(self.zone)}"
        return (f"+proj=tmerc +lat_0={self.lat0!r} +lon_0={self.lon0!r} +k=1 +x_0=0 +y_0=0 "
                "+ellps=WGS84 +units=m +no_defs")

    def _transformer(self, inverse: bool = False):
        cache = self.__dict__.get("_tf")
        if cache is None:
            from pyproj import Transformer

            fwd = Transformer.from_crs("EPSG:4326", self.crs, always_xy=True)
            inv = Transformer.from_crs(self.crs, "EPSG:4326", always_xy=True)
            cache = (fwd, inv)
            object.__setattr__(self, "_tf", cache)  # a lazy cache, not a change of value
        return cache[1] if inverse else cache[0]

    # -- conversions ---------------------------------------------------------------------
    def forward(self, lat_deg, lon_deg) -> np.ndarray:
        """(N,) latitude, (N,) longitude degrees -> (N, 2) x east, y north map metres."""
        lat = np.asarray(lat_deg, float)
        lon = np.asarray(lon_deg, float)
        e, n = self._transformer().transform(lon, lat)
        return np.stack([np.asarray(e, float) - self.offset_m[0], np.asarray(n, float) - self.offset_m[1]], -1)

    def inverse(self, x, y) -> np.ndarray:
        """(N,) x, (N,) y map metres -> (N, 2) latitude, longitude degrees."""
        e = np.asarray(x, float) + self.offset_m[0]
        n = np.asarray(y, float) + self.offset_m[1]
        lon, lat = self._transformer(inverse=True).transform(e, n)
        return np.stack([np.asarray(lat, float), np.asarray(lon, float)], -1)

    # -- naming and records --------------------------------------------------------------
    @property
    def name(self) -> str:
        """Short frame name, e.g. ``utm32N-(456000,5428000)`` or ``tmerc(49.0064676,8.4353548)``."""
        if self.kind == "utm":
            return f"utm{self.zone}{self.hemisphere}-({self.offset_m[0]:.0f},{self.offset_m[1]:.0f})"
        return f"tmerc({self.lat0:.7f},{self.lon0:.7f})"

    def to_json(self) -> dict:
        """Everything needed to undo the projection (the ``projection`` key of a map sidecar)."""
        d = {"kind": self.kind, "crs": self.crs, "offset_m": list(self.offset_m), "name": self.name,
             "meaning": "x, y = projected easting, northing minus offset_m (WGS84)"}
        if self.kind == "utm":
            d |= {"zone": int(self.zone), "hemisphere": self.hemisphere}
        else:
            d |= {"lat0": self.lat0, "lon0": self.lon0}
        return d

    @classmethod
    def from_json(cls, d: Mapping) -> "Projection":
        if d.get("kind") == "utm":
            return cls("utm", zone=int(d["zone"]), hemisphere=str(d["hemisphere"]),
                       offset_m=tuple(d.get("offset_m", (0.0, 0.0))))
        return cls(str(d.get("kind")), lat0=float(d["lat0"]), lon0=float(d["lon0"]),
                   offset_m=tuple(d.get("offset_m", (0.0, 0.0))))


def projection_for(lat, lon, *, kind: str = "auto") -> Projection:
    """The projection of a map whose points have latitudes ``lat`` and longitudes ``lon``.

    Parameters
    ----------
    lat, lon : array-likes of degrees (all the map's points, or just its bounding box).
    kind : "auto" (UTM unless the map is too wide or too polar for its zone, see the module
        docstring), "utm" or "tmerc".
    """
    lat = np.asarray(lat, float).ravel()
    lon = np.asarray(lon, float).ravel()
    if not len(lat) or not (np.isfinite(lat).all() and np.isfinite(lon).all()):
        raise ValueError("projection_for needs finite latitudes and longitudes")
    if np.abs(lat).max() > 90 or np.abs(lon).max() > 180:
        raise ValueError("latitude must be within +-90 and longitude within +-180 degrees")
    if kind not in ("auto", "utm", "tmerc"):
        raise ValueError(f"kind must be 'auto', 'utm' or 'tmerc', got {kind!r}")
    lat_c = float((lat.min() + lat.max()) / 2)
    lon_c = float((lon.min() + lon.max()) / 2)
    if lon.max() - lon.min() > 180.0:
        # across the antimeridian (Fiji, Chukotka): the centre of the short arc. The plain mean lies on
        # the far side of the globe, where the projection turned the map by 180 degrees (north down)
        east = np.where(lon < 0.0, lon + 360.0, lon)
        lon_c = float((east.min() + east.max()) / 2)
        lon_c = lon_c - 360.0 if lon_c > 180.0 else lon_c
    zone, hemi = utm_zone(lat_c, lon_c)
    if kind == "auto":
        cm = -183.0 + 6.0 * zone
        off = (lon - cm + 180.0) % 360.0 - 180.0  # degrees east of the zone's meridian, the short way
        reach = float(np.abs(off).max())
        polar = lat.max() > 84.0 or lat.min() < -80.0
        kind = "tmerc" if polar or reach > 3.0 + _ZONE_SLACK_DEG else "utm"
    if kind == "tmerc":
        return Projection("tmerc", lat0=round(lat_c, 7), lon0=round(lon_c, 7))
    p = Projection("utm", zone=zone, hemisphere=hemi)
    e, n = p.forward([lat_c], [lon_c])[0]
    return Projection("utm", zone=zone, hemisphere=hemi,
                      offset_m=(math.floor(e / 1000.0) * 1000.0, math.floor(n / 1000.0) * 1000.0))


def looks_like_lonlat(xy: np.ndarray) -> bool:
    """True when (N, 2) coordinates can only be longitude/latitude degrees: all within
    +-180 / +-90 and spanning at most 5 units (5 degrees is a region of ~500 km; 5 metres
    is no map anyone localizes in)."""
    a = np.asarray(xy, float).reshape(-1, 2)
    if not len(a) or not np.isfinite(a).all():
        return False
    span = a.max(0) - a.min(0)
    return bool(np.abs(a[:, 0]).max() <= 180 and np.abs(a[:, 1]).max() <= 90 and span.max() <= 5.0)
