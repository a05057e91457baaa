"""nuScenes -> dataset format v1, by the paper's protocol (no nuscenes-devkit needed).

Per keyframe (``sample``) of every scene of the split, in scene order:

* truth = the ego pose of the ``LIDAR_TOP`` keyframe ``sample_data`` (x, y and the yaw of
  its quaternion), in the map frame of the scene's location;
* window = truth + uniform(-200, 200) m per axis, 500 m x 500 m at 0.5 m/px, 10 x 10
  grid (:func:`bevclassic.synth.search_window.perturbed_window`, seeded per sample), and a 500 m
  crop of the map expansion ``maps/expansion/<location>.json`` per sample, as the paper
  crops (``map_mode="shared"`` writes one map per location instead);
* context: ``night`` / ``rain`` when the scene description says so;
* history: the ``history`` previous keyframes of the scene, with their exact relative
  poses;
* sensors: the LIDAR_TOP sweep (``nuscenes_bin``) and the six cameras with their
  intrinsics and ego-from-sensor extrinsics, linked (or copied) under ``sensors/``;
* query: the ground-truth BEV raster rendered from the map at the truth (the paper's
  "ground-truth segmentation" upper bound); ``gt_query=False`` leaves only sensors.

Tables read: scene, sample, sample_data, ego_pose, calibrated_sensor, sensor, log. A record without a key the
builder reads, a token (or a scene name) given twice, a pose that is not finite numbers and a ``next`` chain that
comes back to a sample are errors naming the table, the record and the key.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from .._checks import is_finite_number
from .._io import atomic_write_text, load_json
from ..dataset import DatasetWriter, HistoryFrame, Sample
from ..errors import InputError
from ..geometry import QUERY_M, EgoFrame, Pose2D
from ..synth.search_window import perturbed_window, sample_rng
from ..raster import CLASSES
from ..vector.nuscenes import read_nuscenes_map
from .common import BuildSummary, MapStore, check_inside, link_sensor

__all__ = ["build_nuscenes", "scenes_of_split", "quaternion_matrix"]

# scene numbers of the official val split (nuscenes-devkit utils/splits.py), as ranges
_VAL_RANGES = ((3, 3), (12, 18), (35, 36), (38, 39), (92, 110), (221, 221), (268, 278), (329, 332),
               (344, 346), (519, 524), (552, 565), (625, 627), (629, 630), (632, 638), (770, 771),
               (775, 775), (777, 778), (780, 784), (794, 800), (802, 802), (904, 917), (919, 931),
               (962, 963), (966, 969), (971, 972), (1059, 1073))
_MINI_VAL = ("scene-0103", "scene-0916")
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")


def _val_scenes() -> set[str]:
    return {f"scene-{n:04d}" for a, b in _VAL_RANGES for n in range(a, b + 1)}


def scenes_of_split(split: str, version: str, all_scenes: list[str]) -> list[str]:
    """Scene names of ``split`` among ``all_scenes`` (the scenes of the tables).

    ``val``/``train`` (v1.0-trainval) and ``mini_val``/``mini_train`` (v1.0-mini) follow
    the official split; ``all`` takes every scene. Train = the version's scenes not in val.
    """
    val = _val_scenes() if "mini" not in split else set(_MINI_VAL)
    if split == "all":
        return sorted(all_scenes)
    if split in ("val", "mini_val"):
        return sorted(s for s in all_scenes if s in val)
    if split in ("train", "mini_train"):
        return sorted(s for s in all_scenes if s not in val)
    raise ValueError(f"unknown split {split!r}; choose val, train, mini_val, mini_train or all")


def quaternion_matrix(q) -> np.ndarray:
    """(w, x, y, z) quaternion -> 3x3 rotation matrix (normalised first); a ValueError where it has no length
    (all zeros, or so small that its squares underflow), which the builders name with their file and key."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0:
        raise ValueError(f"zero quaternion {q!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _se3(rec: dict, *, file, key) -> np.ndarray:
    """The 4x4 pose of a record's ``translation`` [x, y, z] and ``rotation`` [w, x, y, z]; ``key`` names the record
    (``ego_pose(TOKEN)``) in the error: a NaN or a string there ("100") went on as a number, to a traceback."""
    for field, n in (("translation", 3), ("rotation", 4)):
        v = rec.get(field)
        if not (isinstance(v, list) and len(v) == n and all(is_finite_number(x) for x in v)):
            raise InputError(f"must be {n} finite numbers ({'[x, y, z]' if n == 3 else '[w, x, y, z]'}), got {v!r:.80}",
                             file=file, key=f"{key}.{field}")
    m = np.eye(4)
    try:
        m[:3, :3] = quaternion_matrix(rec["rotation"])
    except ValueError:  # its one check: no length to normalise (four finite numbers, above)
        raise InputError(f"is a zero quaternion {rec['rotation']!r}: no rotation", file=file,
                         key=f"{key}.rotation") from None
    m[:3, 3] = np.asarray(rec["translation"], float)
    return m


class _Tables:
    def __init__(self, dataroot: Path, version: str):
        self.dir = dataroot / version
        if not self.dir.is_dir():
            raise InputError(f"nuScenes tables folder not found (version {version!r})", file=self.dir)
        self.files = {}
        for name in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log"):
            path = self.dir / f"{name}.json"
            rows = load_json(path, what="nuScenes table")
            if not isinstance(rows, list):
                raise InputError("a nuScenes table must be a JSON list of records", file=path)
            self.files[name] = path
            setattr(self, name, _by_unique(rows, "token", path))

    def get(self, table: str, token: str, *, where: str) -> dict:
        rec = getattr(self, table).get(token)
        if rec is None:
            raise InputError(f"{table} token {token!r} does not exist", file=self.files[table], key=where)
        return rec

    def field(self, table: str, rec: dict, key: str):
        """``rec[key]`` of a record of ``table``, else an error naming the table, the record and the key."""
        if key not in rec:
            raise InputError(f"the record has no {key!r}", file=self.files[table],
                             key=f"{table}({rec.get('token', '?')}).{key}")
        return rec[key]


def _by_unique(rows: list, key: str, path: Path) -> dict:
    """The records of a table by ``key`` (a token, a scene's name), each once: a value given twice is an error
    naming both records (the last was kept, silently: a val scene replaced by a train scene of the same name)."""
    out: dict = {}
    first: dict = {}
    for i, r in enumerate(rows):
        if not isinstance(r, dict) or key not in r:
            continue
        v = r[key]
        if v in out:
            raise InputError(f"{v!r} is the {key} of records {first[v]} and {i} (counted from 0): which one is meant "
                             f"cannot be told", file=path, key=f"[{i}].{key}")
        out[v], first[v] = r, i
    return out


def build_nuscenes(dataroot, out, *, version: str = "v1.0-trainval", split: str = "val", seed: int = 0,
                   resolution: float = 0.5, window_m: float = 500.0, max_offset_m: float = 200.0,
                   query_m: float = QUERY_M, history: int = 2, gt_query: bool = True, cameras: bool = True,
                   copy_sensors: bool = False, map_mode: str = "per-sample", scenes: list[str] | None = None,
                   max_samples: int | None = None, overwrite: bool = False,
                   progress: Callable[[int], None] | None = None) -> BuildSummary:
    """Write the nuScenes keyframes of ``split`` as a format-v1 dataset.

    Parameters
    ----------
    dataroot : nuScenes root (holds ``<version>/*.json``, ``samples/``, ``maps/expansion/``).
    out : dataset folder.
    version, split : tables version and split (see :func:`scenes_of_split`); ``scenes``
        overrides the split with explicit scene names.
    seed : window seed (sample ``i`` of the run uses :func:`bevclassic.synth.search_window.sample_rng`).
    history : previous keyframes per sample (each with its ground-truth query).
    gt_query : also write the ground-truth BEV query of each keyframe.
    cameras : reference the six cameras.
    copy_sensors : copy sensor files instead of symlinking them.
    map_mode : "per-sample" (the paper's 500 m crops) or "shared" (one map per location).
    max_samples : stop after this many samples.
    """
    dataroot = Path(dataroot)
    out = Path(out)
    tb = _Tables(dataroot, version)
    for sc in tb.scene.values():
        tb.field("scene", sc, "name")
    by_name = _by_unique(list(tb.scene.values()), "name", tb.files["scene"])
    names = list(scenes) if scenes else scenes_of_split(split, version, list(by_name))
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise InputError(f"scene(s) {unknown[:3]} not in the tables", file=tb.files["scene"], key="name")
    if not names:
        raise InputError(f"split {split!r} has no scenes in {version}", file=tb.files["scene"])
    # keyframe sample_data per sample and channel
    key_sd: dict[str, dict[str, dict]] = {}
    for sd in tb.sample_data.values():
        if not sd.get("is_key_frame", False):
            continue
        cs = tb.get("calibrated_sensor", tb.field("sample_data", sd, "calibrated_sensor_token"),
                    where=f"sample_data({sd['token']})")
        sensor = tb.get("sensor", tb.field("calibrated_sensor", cs, "sensor_token"),
                        where=f"calibrated_sensor({cs['token']})")
        ch = tb.field("sensor", sensor, "channel")
        key_sd.setdefault(tb.field("sample_data", sd, "sample_token"), {})[ch] = sd

    def location(scene) -> str:
        log = tb.get("log", tb.field("scene", scene, "log_token"), where=f"scene({scene['name']}).log_token")
        return tb.field("log", log, "location")

    names.sort(key=lambda n: (location(by_name[n]), n))  # one location's map in memory at a time
    qframe = EgoFrame.square(query_m, resolution)
    n_written = 0
    n_maps = 0
    cur_loc, store = None, None
    with DatasetWriter(out, classes=CLASSES, grid_cells=10, overwrite=overwrite,
                       allow_outside_paths=not copy_sensors) as w:  # symlinked sensors
        atomic_write_text(out / "nuscenes.json", json.dumps({
            "generator": "bevclassic.builders.build_nuscenes", "dataroot": str(dataroot), "version": version,
            "split": split, "scenes": names, "seed": seed, "resolution": resolution, "window_m": window_m,
            "max_offset_m": max_offset_m, "query_m": query_m, "history": history, "gt_query": gt_query,
            "map_mode": map_mode}, indent=2) + "\n")
        for name in names:
            scene = by_name[name]
            loc = location(scene)
            if loc != cur_loc:
                if store is not None:
                    n_maps += store.n_maps
                mpath = dataroot / "maps" / "expansion" / f"{loc}.json"
                if not mpath.is_file():
                    raise InputError(f"map expansion of {loc!r} not found (install the nuScenes map "
                                     "expansion pack)", file=mpath)
                store = MapStore(w, read_nuscenes_map(mpath), name=loc, resolution=resolution,
                                 window_m=window_m, mode=map_mode)
                cur_loc = loc
            desc = str(scene.get("description", "")).lower()
            context = {"night": "night" in desc, "rain": "rain" in desc}
            token = scene.get("first_sample_token")
            frames: list[tuple[str, Pose2D]] = []
            k = 0
            chain: set[str] = set()
            prev = None
            while token:
                if token in chain:  # the chain went round for ever, writing the same keyframes again and again
                    raise InputError(f"scene {name}: the sample chain comes back to {token!r}", file=tb.files["sample"],
                                     key=f"sample({prev}).next")
                chain.add(token)
                smp = tb.get("sample", token, where=f"scene({name}) sample chain")
                sds = key_sd.get(token, {})
                if "LIDAR_TOP" not in sds:
                    raise InputError(f"sample {token!r} has no LIDAR_TOP keyframe", file=tb.files["sample_data"],
                                     key="sample_token")
                lsd = sds["LIDAR_TOP"]
                ego_token = tb.field("sample_data", lsd, "ego_pose_token")
                ego = _se3(tb.get("ego_pose", ego_token, where=f"sample_data({lsd['token']})"),
                           file=tb.files["ego_pose"], key=f"ego_pose({ego_token})")
                pose = Pose2D.from_matrix(ego)
                sid = f"{name}_{k:04d}"
                check_inside(pose, store.bounds, f"sample {token}: the ego pose", file=tb.files["ego_pose"],
                             key=f"ego_pose({ego_token}).translation", hint="another location's map?")
                rng = sample_rng(seed, n_written)
                window = perturbed_window(pose.xy, rng, map_bounds=store.bounds, window_m=window_m,
                                          max_offset_m=max_offset_m, resolution=resolution)
                map_rel, _ = store.map_for(sid, window)
                sensors = _sensors(tb, dataroot, out, sds, copy_sensors, cameras)
                q = store.query(pose, qframe)
                qrel, qvrel = w.write_query(sid, q, write_valid=True) if gt_query else (None, None)
                hist = []
                if gt_query:
                    for j, (hid, hpose) in enumerate(frames[-history:] if history > 0 else []):
                        hrel, hvrel = w.write_query(f"{sid}_h{j}", store.query(hpose, qframe), write_valid=True)
                        hist.append(HistoryFrame(hrel, pose.inverse() @ hpose, hvrel))
                w.add_sample(Sample(id=sid, map=map_rel, window=window, pose=pose, query=qrel,
                                    query_resolution_m=resolution, history=tuple(hist), context=context,
                                    sensors=sensors, query_valid=qvrel,
                                    extra={"scene": name, "sample_token": token, "location": loc}))
                frames.append((sid, pose))
                n_written += 1
                k += 1
                if progress is not None:
                    progress(1)
                if max_samples is not None and n_written >= max_samples:
                    break
                prev, token = token, smp.get("next") or None
            if max_samples is not None and n_written >= max_samples:
                break
    if store is not None:
        n_maps += store.n_maps
    return BuildSummary(out, n_written, n_maps, map_mode)


def _sensors(tb: _Tables, dataroot: Path, out: Path, sds: dict, copy: bool, cameras: bool) -> dict:
    lsd = sds["LIDAR_TOP"]
    cs = tb.get("calibrated_sensor", lsd["calibrated_sensor_token"], where=f"sample_data({lsd['token']})")
    fn = tb.field("sample_data", lsd, "filename")
    rel = "sensors/" + fn
    link_sensor(dataroot / fn, out / rel, copy)
    T = _se3(cs, file=tb.files["calibrated_sensor"], key=f"calibrated_sensor({cs['token']})")
    entry = {"lidar": rel, "lidar_format": "nuscenes_bin", "T_ego_lidar": T.tolist()}
    if cameras:
        cams = []
        for ch in CAMERAS:
            if ch not in sds:
                continue
            sd = sds[ch]
            ccs = tb.get("calibrated_sensor", sd["calibrated_sensor_token"], where=f"sample_data({sd['token']})")
            K = ccs.get("camera_intrinsic")
            if not K:
                raise InputError("camera without camera_intrinsic", file=tb.files["calibrated_sensor"],
                                 key=ccs["token"])
            fn = tb.field("sample_data", sd, "filename")
            crel = "sensors/" + fn
            link_sensor(dataroot / fn, out / crel, copy)
            cams.append({"name": ch, "image": crel, "K": np.asarray(K, float).tolist(),
                         "T_ego_cam": _se3(ccs, file=tb.files["calibrated_sensor"],
                                           key=f"calibrated_sensor({ccs['token']})").tolist()})
        if cams:
            entry["cameras"] = cams
    return entry
