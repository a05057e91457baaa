"""The Python API for a user's own arrays: one call from a query and a map to a pose.

``import bevclassic as bc`` gives :func:`localize` as ``bc.localize``; the other
names of the API (``bc.Localizer``, ``bc.Dataset``, ``bc.evaluate``, ``bc.preset``)
are the toolkit's own classes and functions, re-exported lazily by the package.

Arrays follow the dataset format's conventions (``docs/dataset-format.md``): a map is
north-up (row 0 = the north edge ``y_max``, column 0 = the west edge ``x_min``); a
query is ego-centred and forward-up (ego +x towards row 0, ego +y towards column 0,
the ego origin at the raster's centre). Either may be a single-channel uint8 bitmask
(bit ``i`` = class ``i``) or a ``(C, H, W)`` stack in the order of ``classes``.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from ._checks import is_finite_number
from .geometry import EgoFrame, MapFrame, four_numbers
from .raster import CLASSES, BEVRaster, MapRaster, decode_bitmask

__all__ = ["localize", "as_query", "as_map"]


def _layers(a: Any, classes: Sequence[str], what: str) -> np.ndarray:
    import os

    if isinstance(a, (str, os.PathLike)):  # was "expected an (H, W) uint8 bitmask ..., got shape ()"
        raise ValueError(f"{what}: got the file path {str(a)!r}; pass the array: read a bitmask PNG with "
                         "cv2.imread(path, cv2.IMREAD_UNCHANGED) (a dataset's samples: bc.Dataset)")
    if isinstance(classes, str):  # read one letter a class: "duplicate class names in ('d', 'r', ...)"
        raise ValueError(f"classes must be a sequence of class names, got the string {classes!r:.60}; one class "
                         f"is ({classes!r:.60},)")
    arr = np.asarray(a)
    if arr.ndim == 2:
        if arr.dtype != np.uint8:
            # a nested list comes as int64: "got int64" named a type the caller never wrote
            given = f"a {type(a).__name__} (read as {arr.dtype})" if not isinstance(a, np.ndarray) else arr.dtype
            fits = arr.dtype.kind in "iu" and arr.size and 0 <= int(arr.min()) and int(arr.max()) <= 255
            hint = "; its values are 0-255: np.asarray(a, np.uint8) if they are bitmasks" if fits else ""
            raise ValueError(f"{what}: a 2-D array must be a uint8 bitmask (bit i = class i), got {given}{hint}")
        if len(classes) < 8 and np.any(arr >> len(classes)):  # decoding would drop them: a wrong class list
            raise ValueError(f"{what}: the bitmask sets bits above the {len(classes)} classes {tuple(classes)}")
        return decode_bitmask(arr, len(classes))
    if arr.ndim == 3:
        if arr.shape[0] != len(classes) and arr.shape[-1] == len(classes):  # channels last (an image library's)
            raise ValueError(f"{what}: got an (H, W, C) array of shape {arr.shape}; a stack is (C, H, W), one "
                             f"layer per class: pass np.moveaxis(a, -1, 0)")
        if arr.shape[0] != len(classes) and arr.shape[-1] in (3, 4) and arr.dtype == np.uint8:
            # cv2.imread(png) without the flag: the bitmask in every colour channel
            raise ValueError(f"{what}: got an (H, W, {arr.shape[-1]}) array of shape {arr.shape}: a colour image? "
                             "A bitmask PNG read by cv2.imread without cv2.IMREAD_UNCHANGED comes as 3 channels; "
                             "read it with cv2.imread(path, cv2.IMREAD_UNCHANGED) (one uint8 channel)")
        if arr.shape[0] != len(classes):
            raise ValueError(f"{what}: a (C, H, W) stack needs C = {len(classes)} layers (one per class of "
                             f"{tuple(classes)}), got {arr.shape[0]}")
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"{what}: a (C, H, W) stack must hold numbers, got {arr.dtype}")
        if arr.dtype != bool and arr.size:
            lo, hi = float(np.min(arr)), float(np.max(arr))  # NaN propagates into both
            if math.isnan(lo) or math.isnan(hi):  # "got nan to nan" said neither how many nor where
                bad = np.isnan(arr)
                c, r, k = (int(i[0]) for i in np.nonzero(bad))
                raise ValueError(f"{what}: a (C, H, W) stack must hold values in [0, 1]; it holds "
                                 f"{int(bad.sum())} NaN value(s) (the first at layer {c} ({classes[c]}), row {r}, "
                                 f"column {k}): np.nan_to_num(a) reads them as absent")
            if not (0.0 <= lo and hi <= 1.0):  # -1 read as "nothing there", 0/255 as certain
                raise ValueError(f"{what}: a (C, H, W) stack must hold values in [0, 1], got {lo:g} to {hi:g}")
        return arr
    raise ValueError(f"{what}: expected an (H, W) uint8 bitmask or a (C, H, W) stack, got shape {arr.shape}")


def as_query(query: BEVRaster | np.ndarray, *, resolution: float | None = None, valid: np.ndarray | None = None,
             classes: Sequence[str] = CLASSES) -> BEVRaster:
    """A :class:`BEVRaster` from a user's array (returned as is when it already is one).

    Parameters
    ----------
    query : BEVRaster, (H, W) uint8 bitmask or (C, H, W) array
        Ego-centred, forward-up; a stack holds values in [0, 1], a bitmask no bit above the
        classes (either is refused otherwise).
    resolution : float
        Metres per pixel of ``query`` (default 0.5, the format's); a positive finite number, named
        ``query_resolution`` in the error as :func:`localize` takes it.
    valid : (H, W) bool array, optional
        Where the sensors observed the ground (default: everywhere). Give it when the query has
        unobserved parts: without it they count as ground seen empty, and a wrong placement can
        then score, and be rated (p_2m), as if it were right.

    A :class:`BEVRaster` carries its own resolution and validity: with one, a ``resolution``
    other than its own, or any ``valid``, is refused.
    """
    if resolution is not None and not is_finite_number(resolution, positive=True):
        # named as localize names it: the frame's "resolution must be ..." read as the map's, which the same call
        # gives as resolution=
        raise ValueError(f"query_resolution must be a positive finite number (metres per query pixel), got "
                         f"{resolution!r}")
    if isinstance(query, BEVRaster):
        if resolution is not None and float(resolution) != query.resolution:
            raise ValueError(f"query is a BEVRaster at {query.resolution:g} m/px; query_resolution={resolution!r} "
                             "applies to an array (the raster's own frame is used)")
        if valid is not None:
            raise ValueError("query is a BEVRaster, which carries its own validity mask; query_valid applies to "
                             "an array (build the BEVRaster with valid=...)")
        return query
    layers = _layers(query, classes, "query").astype(np.float32)
    if valid is not None and np.shape(valid) != layers.shape[1:]:  # the raster's words named no argument
        raise ValueError(f"the validity mask (query_valid) is {np.shape(valid)}, the query {layers.shape[1:]}: one "
                         "flag per query pixel (True where the ground was observed)")
    res = 0.5 if resolution is None else resolution
    return BEVRaster(layers, tuple(classes), EgoFrame(layers.shape[1:], res), valid)


def as_map(map_raster: MapRaster | np.ndarray, *, resolution: float | None = None,
           bounds: Sequence[float] | None = None, classes: Sequence[str] = CLASSES) -> MapRaster:
    """A :class:`MapRaster` from a user's array and its georeference (world metres).

    Parameters
    ----------
    map_raster : MapRaster, (H, W) uint8 bitmask or (C, H, W) array
        North-up; a stack holds values in [0, 1] (non-zero = the class is there).
    resolution : float
        Metres per pixel (required for an array).
    bounds : (x_min, y_min, x_max, y_max)
        World bounds (required for an array); ``(y_max - y_min) / resolution`` must equal H
        and ``(x_max - x_min) / resolution`` W.
    """
    if isinstance(map_raster, MapRaster):
        given = [k for k, v, own in (("resolution", resolution, map_raster.resolution),
                                     ("bounds", bounds, map_raster.bounds))
                 if v is not None and tuple(np.atleast_1d(np.asarray(v, float))) != tuple(np.atleast_1d(own))]
        if given:  # a MapRaster's frame is used: other bounds / resolution were ignored without a word
            raise ValueError(f"map is a MapRaster (bounds {map_raster.bounds}, {map_raster.resolution:g} m/px); "
                             f"{' and '.join(given)} apply to an array")
        return map_raster
    if resolution is None or bounds is None:
        raise ValueError("a map given as an array needs its resolution (m/px) and bounds "
                         "(x_min, y_min, x_max, y_max)")
    layers = _layers(map_raster, classes, "map").astype(bool)
    return MapRaster(layers, tuple(classes), MapFrame(four_numbers(bounds, "bounds"), resolution))


def localize(query: BEVRaster | np.ndarray, map_raster: MapRaster | np.ndarray, *,
             resolution: float | None = None, bounds: Sequence[float] | None = None,
             query_resolution: float | None = None, query_valid: np.ndarray | None = None,
             classes: Sequence[str] = CLASSES, window: Sequence[float] | None = None,
             grid_cells: int | tuple[int, int] | None = None, cell_m: float | None = None,
             preset: str | Mapping | None = None, overrides: Mapping | None = None, localizer=None):
    """Localize one BEV query on a map: the whole pipeline in one call.

    Parameters
    ----------
    query : BEVRaster or array
        See :func:`as_query`; ``query_resolution`` (default 0.5) and ``query_valid`` apply to an
        array (with a BEVRaster, another resolution or any mask is refused).
    map_raster : MapRaster or array
        See :func:`as_map`; ``resolution`` and ``bounds`` apply to an array (given with a
        MapRaster they must agree with it).
    window : (x_min, y_min, x_max, y_max), optional
        The search region in world metres (default: the whole map), cut into
        ``grid_cells x grid_cells`` cells for the coarse stage (default 10; ``(rows, cols)``
        for another shape), or, with ``cell_m``, into cells of that edge in metres (the
        dataset format's ``cell_m``: windows of any size, a whole city map; the window's
        edges must be whole multiples of it). Give one of the two.
    preset, overrides :
        The localizer configuration (:func:`bevclassic.presets.resolve`: a preset name, a
        JSON file or a mapping such as ``bc.preset("accurate")``; default: the ``fast``
        preset; ``overrides`` as ``--set`` spells them, ``{"aligner.options.corridor_reach_m": 60}``,
        or nested), used when no ``localizer`` is given (with one, they are refused: its
        configuration is the one used).
    localizer : Localizer, optional
        Reuse one across calls: its stages are built once, and the index of the map is kept for the next
        call with the same map (the retriever indexes the whole map, as ``bevclassic eval`` does, so a
        call with a new localizer on a city-sized map spends most of its time and memory on that index:
        a 3 km town about 6 s and 1.1 GB; crop the map to the window plus a few hundred metres to
        spend less, with the answer then that of a dataset of the crop).

    Returns
    -------
    LocalizationResult
        ``.ok`` (a pose was found), ``.pose`` (:class:`~bevclassic.geometry.Pose2D`, world frame),
        ``.p_2m``, ``.hypotheses``, ``.reason`` when not ok. ``ok`` is not a decision to use the
        pose; ``.accepted`` is (``bevclassic localize``'s ACCEPT / REJECT): a pose with ``p_2m >=
        accept_p_2m`` (0.9 by default), None (UNRATED) where p_2m is not calibrated (a
        feature-matching aligner, a retriever other than ``pyramid`` or ``correlation``, a BEV made from
        cameras alone: :func:`bevclassic.integrity.uncalibrated_reason`) or not estimated (``calibration``
        ``none``: p_2m None, no hypotheses).
    """
    from .grid import grid_for
    from .localizer import Localizer
    from .presets import resolve
    from .stages import SensorInput

    q = as_query(query, resolution=query_resolution, valid=query_valid, classes=classes)
    m = as_map(map_raster, resolution=resolution, bounds=bounds, classes=classes)
    if localizer is None:
        localizer = Localizer(resolve(preset, overrides)[1])
    elif preset is not None or overrides is not None:  # they were ignored without a word
        raise ValueError("localizer= is already configured (its config is used); preset= and overrides= apply "
                         "when no localizer is given: build it as bc.Localizer(bc.presets.resolve(preset, "
                         "overrides)[1])")
    elif not isinstance(localizer, Localizer):  # a preset name here was "'str' object has no attribute"
        raise TypeError(f"localizer must be a bc.Localizer, got {type(localizer).__name__} {localizer!r:.60}; "
                        "a preset by name is preset=...")
    # the dataset reader's check (one validator); its GridSpecError (a ValueError) names the argument
    grid = grid_for(window, m.frame, grid_cells=grid_cells, cell_m=cell_m)
    # the window as a view of the whole map's index, as eval serves a dataset's windows: the same answer and a
    # p_2m on the evidence its tables were fitted on (a window index of the crop ranks cells near the edge
    # differently)
    return localizer.localize_map(SensorInput(sensors={}, context={}, query=q), m, grid)
