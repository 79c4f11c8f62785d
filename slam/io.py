"""Trajectory and map files: TUM trajectories (interoperable with evo), trunk maps as CSV and
GeoJSON (and trunk maps read back from CSV: a prior map), associations as CSV.

TUM format: one pose a line, ``timestamp tx ty tz qx qy qz qw``, timestamp in seconds, ``#``
comments allowed. Planar poses are written with tz = z (0 unless given) and a rotation about z.
Writers write to a temporary file and rename it, so a crash never leaves a half-written file.
"""

from __future__ import annotations

import csv
import math
import os
from collections import Counter
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from slam.errors import TrajectoryFileError
from slam.types import Trajectory2D, TrunkMap


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def format_tum(trajectory: Trajectory2D, z_m: NDArray[np.float64] | None = None) -> str:
    """TUM text of a planar trajectory (z from ``z_m`` if given, else 0)."""
    poses = trajectory.poses_xyyaw
    z = np.zeros(len(poses)) if z_m is None else np.asarray(z_m, np.float64)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for stamp, (x, y, yaw), zz in zip(trajectory.stamps_ns, poses, z, strict=True):
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        lines.append(f"{sec}.{nsec:09d} {x:.6f} {y:.6f} {zz:.6f} 0 0 {math.sin(yaw / 2):.9f} {math.cos(yaw / 2):.9f}")
    return "\n".join(lines) + "\n"


def write_tum(path: Path, trajectory: Trajectory2D, z_m: NDArray[np.float64] | None = None) -> None:
    """Write a planar trajectory as a TUM file."""
    atomic_write_text(Path(path), format_tum(trajectory, z_m))


def read_tum(path: Path) -> Trajectory2D:
    """Read a TUM file into a planar trajectory (yaw from the quaternion; z and tilt dropped)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrajectoryFileError(f"{path}: no such trajectory file") from None
    stamps: list[int] = []
    poses: list[tuple[float, float, float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise TrajectoryFileError(
                f"{path}:{lineno}: expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {len(parts)}"
            )
        try:
            values = [float(v) for v in parts[1:]]
        except ValueError:
            raise TrajectoryFileError(f"{path}:{lineno}: non-numeric value in {line!r}") from None
        stamps.append(_seconds_to_ns(parts[0], path, lineno))
        x, y, _z, qx, qy, qz, qw = values
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        poses.append((x, y, yaw))
    if not stamps:
        raise TrajectoryFileError(f"{path}: no poses in the file")
    stamps_arr = np.array(stamps, np.int64)
    if np.any(np.diff(stamps_arr) <= 0):
        bad = int(np.argmax(np.diff(stamps_arr) <= 0)) + 1
        raise TrajectoryFileError(f"{path}: timestamps must increase; pose {bad + 1} is not after pose {bad}")
    return Trajectory2D(stamps_arr, np.array(poses))


def _seconds_to_ns(text: str, path: Path, lineno: int) -> int:
    """Decimal seconds -> integer nanoseconds without float rounding."""
    try:
        if "e" in text.lower():
            return int(round(float(text) * 1e9))
        whole, _, frac = text.partition(".")
        frac = (frac + "000000000")[:9]
        sign = -1 if whole.startswith("-") else 1
        return int(whole or "0") * 1_000_000_000 + sign * int(frac)
    except ValueError:
        raise TrajectoryFileError(f"{path}:{lineno}: bad timestamp {text!r}") from None


def format_trunk_map_csv(trunk_map: TrunkMap, kinds: list[str] | None = None) -> str:
    """CSV text: id, x_m, y_m, (kind), cov_xx, cov_xy, cov_yy, n_observations, diameter_m
    (empty where unknown)."""
    header = (
        "id,x_m,y_m"
        + (",kind" if kinds is not None else "")
        + ",cov_xx_m2,cov_xy_m2,cov_yy_m2,n_observations,diameter_m"
    )
    lines = [header]
    for i in range(len(trunk_map)):
        x, y = trunk_map.positions_xy_m[i]
        c = trunk_map.covariances[i]
        kind = f",{kinds[i]}" if kinds is not None else ""
        diameter = "" if np.isnan(trunk_map.diameters_m[i]) else f"{trunk_map.diameters_m[i]:.4f}"
        lines.append(
            f"{trunk_map.ids[i]},{x:.4f},{y:.4f}{kind},{c[0, 0]:.6g},{c[0, 1]:.6g},{c[1, 1]:.6g},"
            f"{trunk_map.n_observations[i]},{diameter}"
        )
    return "\n".join(lines) + "\n"


TRUNK_MAP_COLUMNS = ("id", "x_m", "y_m")  # what read_trunk_map_csv needs; the rest is optional
_COVARIANCE_COLUMNS = ("cov_xx_m2", "cov_xy_m2", "cov_yy_m2")


def _csv_number(path: Path, lineno: int, col: dict[str, int], cells: list[str], name: str, default: float) -> float:
    """Column ``name`` of one CSV row as a float (``default`` where absent or empty)."""
    if name not in col or cells[col[name]] == "":
        return default
    try:
        return float(cells[col[name]])
    except ValueError:
        raise TrajectoryFileError(f"{path}:{lineno}: {name} is not a number: {cells[col[name]]!r}") from None


def read_trunk_map_csv(path: Path) -> TrunkMap:
    """A trunk map from CSV with a header naming at least ``id, x_m, y_m`` (metres, the map
    frame); ``cov_xx_m2, cov_xy_m2, cov_yy_m2``, ``n_observations`` and ``diameter_m`` are read
    where present (NaN / 0 where absent or empty). Reads what ``format_trunk_map_csv`` writes
    and a simulator's ``truth/trunks.csv`` alike; other columns (``kind``, ``row``) are ignored,
    and so are blank lines and ``#`` comments (errors name the file's own line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrajectoryFileError(f"{path}: no such trunk map file") from None
    except (UnicodeDecodeError, IsADirectoryError):
        raise TrajectoryFileError(f"{path}: not a text file; expected a CSV trunk map") from None
    numbered = [
        (n, line)
        for n, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    rows = [
        (n, [c.strip() for c in cells])
        for (n, _line), cells in zip(numbered, csv.reader(line for _n, line in numbered), strict=True)
    ]
    if not rows:
        raise TrajectoryFileError(f"{path}: empty; expected a header with {', '.join(TRUNK_MAP_COLUMNS)}")
    header = rows[0][1]
    missing = [c for c in TRUNK_MAP_COLUMNS if c not in header]
    if missing:
        raise TrajectoryFileError(
            f"{path}: the header has no {', '.join(missing)} column; a trunk map needs "
            f"{', '.join(TRUNK_MAP_COLUMNS)} (metres), as vitrude localize's trunks.csv has"
        )
    col = {name: header.index(name) for name in header}
    ids, xy, covs, counts, diameters = [], [], [], [], []
    for lineno, cells in rows[1:]:
        if len(cells) != len(header):
            raise TrajectoryFileError(f"{path}:{lineno}: {len(cells)} cells, the header has {len(header)}")
        trunk_id = _csv_number(path, lineno, col, cells, "id", math.nan)
        if not float(trunk_id).is_integer():
            raise TrajectoryFileError(f"{path}:{lineno}: id must be an integer, got {cells[col['id']]!r}")
        x, y = (_csv_number(path, lineno, col, cells, c, math.nan) for c in ("x_m", "y_m"))
        if not (math.isfinite(x) and math.isfinite(y)):
            raise TrajectoryFileError(f"{path}:{lineno}: x_m and y_m must be finite numbers")
        cxx, cxy, cyy = (_csv_number(path, lineno, col, cells, c, math.nan) for c in _COVARIANCE_COLUMNS)
        ids.append(int(trunk_id))
        xy.append((x, y))
        covs.append(((cxx, cxy), (cxy, cyy)))
        counts.append(int(_csv_number(path, lineno, col, cells, "n_observations", 0.0)))
        diameters.append(_csv_number(path, lineno, col, cells, "diameter_m", math.nan))
    repeated = [t for t, n in Counter(ids).items() if n > 1]
    if repeated:
        raise TrajectoryFileError(f"{path}: trunk id {repeated[0]} appears more than once")
    return TrunkMap(
        np.array(ids, np.int64),
        np.array(xy, np.float64).reshape(-1, 2),
        np.array(covs, np.float64).reshape(-1, 2, 2),
        np.array(counts, np.int64),
        np.array(diameters, np.float64),
    )


def format_trunk_map_geojson(
    trunk_map: TrunkMap, origin_lat_lon_deg: tuple[float, float] | None = None, kinds: list[str] | None = None
) -> str:
    """GeoJSON FeatureCollection, one Point per trunk. Without an origin the coordinates are
    local metres (x east, y north; said in the collection's properties); with a geodetic origin
    (the map frame's (0, 0)), longitude / latitude in degrees (``local_to_geodetic``, the
    simulator's GNSS uses the same). Each feature carries id, covariance, sightings and, where
    known, the diameter."""
    import json

    features = []
    for i in range(len(trunk_map)):
        x, y = (float(v) for v in trunk_map.positions_xy_m[i])
        if origin_lat_lon_deg is None:
            coords = [x, y]
        else:
            lat, lon = local_to_geodetic(np.array([[x, y]]), *origin_lat_lon_deg)
            coords = [float(lon[0]), float(lat[0])]
        c = trunk_map.covariances[i]
        props: dict[str, float | int | str] = {
            "id": int(trunk_map.ids[i]),
            "x_m": x,
            "y_m": y,
            "cov_xx_m2": float(c[0, 0]),
            "cov_xy_m2": float(c[0, 1]),
            "cov_yy_m2": float(c[1, 1]),
            "n_observations": int(trunk_map.n_observations[i]),
        }
        if not np.isnan(trunk_map.diameters_m[i]):
            props["diameter_m"] = float(trunk_map.diameters_m[i])
        if kinds is not None:
            props["kind"] = kinds[i]
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": coords}, "properties": props})
    collection: dict = {"type": "FeatureCollection", "features": features}
    if origin_lat_lon_deg is None:
        collection["properties"] = {"coordinates": "local metres (x, y) of the map frame; no geodetic origin given"}
    else:
        collection["properties"] = {"origin_lat_lon_deg": list(origin_lat_lon_deg)}
    return json.dumps(collection, indent=1) + "\n"


EARTH_RADIUS_M = 6_378_137.0  # the sphere the simulator's GNSS uses too


def local_to_geodetic(
    xy_m: NDArray[np.float64], origin_lat_deg: float, origin_lon_deg: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(N, 2) local east/north metres -> (N,) latitude and longitude in degrees, equirectangular
    about the origin on a sphere (metre-level over a vineyard)."""
    xy = np.asarray(xy_m, np.float64).reshape(-1, 2)
    lat = origin_lat_deg + np.degrees(xy[:, 1] / EARTH_RADIUS_M)
    lon = origin_lon_deg + np.degrees(xy[:, 0] / (EARTH_RADIUS_M * math.cos(math.radians(origin_lat_deg))))
    return lat, lon


def format_associations_csv(trunk_ids: NDArray[np.int64], stamps_ns: NDArray[np.int64] | None = None) -> str:
    """One row per observation: measurement_index, (stamp_ns), trunk_id (empty: none)."""
    header = "measurement_index" + (",stamp_ns" if stamps_ns is not None else "") + ",trunk_id"
    lines = [header]
    for k, t in enumerate(np.asarray(trunk_ids, np.int64)):
        stamp = f",{int(stamps_ns[k])}" if stamps_ns is not None else ""
        lines.append(f"{k}{stamp},{'' if t < 0 else int(t)}")
    return "\n".join(lines) + "\n"
