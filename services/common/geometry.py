"""Intersection geometry shared by the controller, comm_5g and the vehicle simulator.

An intersection file (YAML) describes the intersection centre (WGS84), the cooperation-zone radius,
the conflict area and the approach paths.  Everything geometric happens in a local ENU frame (east,
north, metres) centred on the intersection centre; WGS84 <-> ENU conversion is delegated to pymap3d.

Vocabulary:

* **path position** ``p``: signed arc length along a path, measured from the point of the path that is
  closest to the intersection centre: ``p < 0`` while approaching, ``0`` at the centre, ``> 0`` after.
* **proximity**: straight-line (horizontal) distance of a point to the centre, in metres.
* ``ca_entry`` / ``ca_exit``: path positions where a path enters / leaves the conflict area.

Example file::

    name: astazero
    centre: {lat: 57.7830, lon: 12.7800, alt: 0.0}
    cooperation_zone_radius: 300.0
    conflict_area: {length: 15.33}          # or {polygon: [[e, n], ...]}
    paths:
      south_north: {enu: [[0, -400], [0, 400]]}   # or {wgs84: [[lat, lon], ...]}
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path as FsPath
from typing import Any, NamedTuple, overload

import numpy as np
import numpy.typing as npt
import pymap3d
import yaml

__all__ = [
    "Geodetic",
    "Intersection",
    "IntersectionError",
    "Path",
    "point_in_polygon",
    "square_polygon",
]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
ArrayLike = float | npt.ArrayLike

_EPS = 1e-9


def read_yaml(path: str | FsPath, error: Callable[[str, str, str], Exception]) -> Any:
    """A YAML file's content; a missing or unreadable file or bad YAML raises ``error(source, "<file>", why)``."""
    source = str(path)
    try:
        with open(path, encoding="utf-8") as fh:
            return yaml.safe_load(fh)
    except OSError as exc:
        raise error(source, "<file>", f"cannot read: {exc}") from exc
    except yaml.YAMLError as exc:
        raise error(source, "<file>", f"invalid YAML: {exc}") from exc


class IntersectionError(ValueError):
    """Invalid intersection description; ``source`` names the file and ``key`` the offending key."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        super().__init__(f"{source}: {key}: {problem}")
        self.source = source
        self.key = key
        self.problem = problem


class Geodetic(NamedTuple):
    """A WGS84 position (degrees, degrees, metres)."""

    lat: float
    lon: float
    alt: float = 0.0


def square_polygon(length: float) -> FloatArray:
    """Axis-aligned square of side ``length`` centred on the origin (counter-clockwise, ENU)."""
    h = 0.5 * length
    return np.array([[-h, -h], [h, -h], [h, h], [-h, h]], dtype=np.float64)


def point_in_polygon(e: ArrayLike, n: ArrayLike, polygon: FloatArray) -> npt.NDArray[np.bool_]:
    """Vectorised even-odd test of points ``(e, n)`` against a polygon (K, 2); boundary counts as inside."""
    ee = np.asarray(e, dtype=np.float64)
    nn = np.asarray(n, dtype=np.float64)
    pts_e = ee[..., None]
    pts_n = nn[..., None]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > pts_n) != (y1 > pts_n)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (pts_n - y0) * (x1 - x0) / (y1 - y0)
    inside = np.logical_xor.reduce(crosses & (pts_e < x_at), axis=-1)
    # boundary: distance to any edge ~ 0
    dx, dy = x1 - x0, y1 - y0
    seg2 = dx * dx + dy * dy
    t = np.clip(((pts_e - x0) * dx + (pts_n - y0) * dy) / np.where(seg2 > 0, seg2, 1.0), 0.0, 1.0)
    d2 = (x0 + t * dx - pts_e) ** 2 + (y0 + t * dy - pts_n) ** 2
    on_edge = np.any(d2 < 1e-12, axis=-1)
    return np.asarray(inside | on_edge)


def _as_out(x: FloatArray, scalar: bool) -> Any:
    return float(x) if scalar else x


_SCALAR = (float, int)

# WGS84
_A = 6378137.0
_F = 1.0 / 298.257223563
_B = _A * (1.0 - _F)
_E2 = _F * (2.0 - _F)
_EP2 = _E2 / (1.0 - _E2)


class _LocalFrame:
    """The ENU frame of one centre, for scalar conversions (the hot path of every fix; pymap3d stays the
    reference and the path for arrays, and the tests hold the two to a micrometre)."""

    def __init__(self, lat0: float, lon0: float, alt0: float) -> None:
        self.x0, self.y0, self.z0 = _ecef(lat0, lon0, alt0)
        phi, lam = math.radians(lat0), math.radians(lon0)
        self.sp, self.cp, self.sl, self.cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
        self.alt0 = alt0

    def enu(self, lat: float, lon: float, alt: float) -> tuple[float, float]:
        x, y, z = _ecef(lat, lon, alt)
        dx, dy, dz = x - self.x0, y - self.y0, z - self.z0
        east = -self.sl * dx + self.cl * dy
        north = -self.sp * self.cl * dx - self.sp * self.sl * dy + self.cp * dz
        return east, north

    def geodetic(self, e: float, n: float, u: float) -> tuple[float, float]:
        sp, cp, sl, cl = self.sp, self.cp, self.sl, self.cl
        x = self.x0 - sl * e - sp * cl * n + cp * cl * u
        y = self.y0 + cl * e - sp * sl * n + cp * sl * u
        z = self.z0 + cp * n + sp * u
        return _geodetic(x, y, z)


def _ecef(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    phi, lam = math.radians(lat), math.radians(lon)
    sp = math.sin(phi)
    nu = _A / math.sqrt(1.0 - _E2 * sp * sp)
    cp = math.cos(phi)
    return (nu + alt) * cp * math.cos(lam), (nu + alt) * cp * math.sin(lam), (nu * (1.0 - _E2) + alt) * sp


def _geodetic(x: float, y: float, z: float) -> tuple[float, float]:
    """ECEF -> (lat, lon) degrees: Heikkinen's closed form (exact to well below a micrometre)."""
    p = math.hypot(x, y)
    if p < 1e-9:
        return (90.0 if z >= 0 else -90.0), 0.0
    zz = z * z
    f = 54.0 * _B * _B * zz
    g = p * p + (1.0 - _E2) * zz - _E2 * (_A * _A - _B * _B)
    c = _E2 * _E2 * f * p * p / (g * g * g)
    s_ = (1.0 + c + math.sqrt(c * c + 2.0 * c)) ** (1.0 / 3.0)
    k = s_ + 1.0 + 1.0 / s_
    pp = f / (3.0 * k * k * g * g)
    q = math.sqrt(1.0 + 2.0 * _E2 * _E2 * pp)
    r0 = -pp * _E2 * p / (1.0 + q) + math.sqrt(
        max(0.0, 0.5 * _A * _A * (1.0 + 1.0 / q) - pp * (1.0 - _E2) * zz / (q * (1.0 + q)) - 0.5 * pp * p * p)
    )
    v = math.sqrt((p - _E2 * r0) ** 2 + (1.0 - _E2) * zz)
    z0 = _B * _B * z / (_A * v)
    return math.degrees(math.atan((z + _EP2 * z0) / p)), math.degrees(math.atan2(y, x))


class Path:
    """An approach path: a polyline in local ENU metres, parametrised by the path position ``p``.

    Beyond the ends of the polyline, positions are extrapolated along the first / last segment.
    """

    def __init__(self, name: str, enu: npt.ArrayLike, conflict_area: FloatArray | None = None) -> None:
        pts = np.asarray(enu, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
            raise ValueError(f"path {name!r}: need at least two (east, north) points")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        keep = np.concatenate([[True], seg_len > _EPS])  # drop repeated points
        pts = pts[keep]
        if pts.shape[0] < 2:
            raise ValueError(f"path {name!r}: all points coincide")
        self.name = name
        self.points: FloatArray = pts
        seg = np.diff(pts, axis=0)
        self._seg: FloatArray = seg
        self._seg_len: FloatArray = np.hypot(seg[:, 0], seg[:, 1])
        self._s: FloatArray = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self.length: float = float(self._s[-1])
        self._heading: FloatArray = np.arctan2(seg[:, 0], seg[:, 1])  # clockwise from north
        # the same as Python floats, for the scalar paths (one fix at a time: numpy costs more than the math)
        self._py_pts = [(float(a), float(b)) for a, b in pts]
        self._py_seg = [(float(a), float(b)) for a, b in seg]
        self._py_len = [float(x) for x in self._seg_len]
        self._py_s = [float(x) for x in self._s]
        self._py_heading = [float(x) for x in self._heading]
        # origin of the path position: closest point to the centre (origin of ENU)
        self._s0: float = 0.0
        self._s0 = float(self._project_s(np.zeros(1), np.zeros(1))[0])
        self.ca_entry: float = math.nan
        self.ca_exit: float = math.nan
        if conflict_area is not None:
            self.ca_entry, self.ca_exit = self._conflict_bounds(conflict_area)

    # -- internal -----------------------------------------------------------------------------------
    def _project_s(self, e: FloatArray, n: FloatArray) -> FloatArray:
        """Arc length (from the first point) of the closest polyline point, vectorised over points."""
        a = self.points[:-1]
        d = self._seg
        l2 = self._seg_len**2
        pe = e[..., None] - a[:, 0]
        pn = n[..., None] - a[:, 1]
        t = np.clip((pe * d[:, 0] + pn * d[:, 1]) / l2, 0.0, 1.0)
        de = pe - t * d[:, 0]
        dn = pn - t * d[:, 1]
        dist2 = de * de + dn * dn
        k = np.argmin(dist2, axis=-1)
        tk = np.take_along_axis(t, k[..., None], axis=-1)[..., 0]
        s = self._s[k] + tk * self._seg_len[k]
        # extrapolate before the start / after the end along the first / last segment
        t_first = (pe[..., 0] * d[0, 0] + pn[..., 0] * d[0, 1]) / l2[0]
        t_last = (pe[..., -1] * d[-1, 0] + pn[..., -1] * d[-1, 1]) / l2[-1]
        s = np.where((k == 0) & (t_first < 0.0), t_first * self._seg_len[0], s)
        s = np.where((k == len(d) - 1) & (t_last > 1.0), self._s[-2] + t_last * self._seg_len[-1], s)
        return np.asarray(s, dtype=np.float64)

    def _conflict_bounds(self, polygon: FloatArray) -> tuple[float, float]:
        """Path positions of the first entry into and last exit from the polygon."""
        a = self.points[:-1]
        d = self._seg
        q0 = polygon
        q1 = np.roll(polygon, -1, axis=0)
        e = q1 - q0  # polygon edges (K, 2)
        # solve a + t d = q0 + u e for every (segment, edge) pair
        denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
        w0 = q0[None, :, 0] - a[:, None, 0]
        w1 = q0[None, :, 1] - a[:, None, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w0 * e[None, :, 1] - w1 * e[None, :, 0]) / denom
            u = (w0 * d[:, None, 1] - w1 * d[:, None, 0]) / denom
        ok = (np.abs(denom) > _EPS) & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
        s_hits = (self._s[:-1, None] + t * self._seg_len[:, None])[ok]
        start_in = bool(point_in_polygon(self.points[0, 0], self.points[0, 1], polygon))
        end_in = bool(point_in_polygon(self.points[-1, 0], self.points[-1, 1], polygon))
        candidates = list(s_hits)
        if start_in:
            candidates.append(0.0)
        if end_in:
            candidates.append(self.length)
        if not candidates:
            raise ValueError(f"path {self.name!r} does not pass through the conflict area")
        return float(min(candidates)) - self._s0, float(max(candidates)) - self._s0

    # -- public -------------------------------------------------------------------------------------
    @overload
    def position_at(self, p: float) -> tuple[float, float]: ...
    @overload
    def position_at(self, p: npt.ArrayLike) -> tuple[Any, Any]: ...
    def position_at(self, p: Any) -> tuple[Any, Any]:
        """ENU ``(e, n)`` of path position(s) ``p`` (extrapolated linearly beyond the ends)."""
        if type(p) in _SCALAR:
            k = self._py_segment(p + self._s0)
            frac = (p + self._s0 - self._py_s[k]) / self._py_len[k]
            (e0, n0), (de, dn) = self._py_pts[k], self._py_seg[k]
            return e0 + frac * de, n0 + frac * dn
        scalar = np.ndim(p) == 0
        s = np.asarray(p, dtype=np.float64) + self._s0
        ks = np.clip(np.searchsorted(self._s, s, side="right") - 1, 0, len(self._seg) - 1)
        frac = (s - self._s[ks]) / self._seg_len[ks]
        e = self.points[ks, 0] + frac * self._seg[ks, 0]
        n = self.points[ks, 1] + frac * self._seg[ks, 1]
        return _as_out(e, scalar), _as_out(n, scalar)

    @overload
    def heading_at(self, p: float) -> float: ...
    @overload
    def heading_at(self, p: npt.ArrayLike) -> Any: ...
    def heading_at(self, p: Any) -> Any:
        """Heading (rad, clockwise from north, in (-pi, pi]) of the path at path position(s) ``p``."""
        if type(p) in _SCALAR:
            return self._py_heading[self._py_segment(p + self._s0)]
        scalar = np.ndim(p) == 0
        s = np.asarray(p, dtype=np.float64) + self._s0
        k = np.clip(np.searchsorted(self._s, s, side="right") - 1, 0, len(self._seg) - 1)
        return _as_out(self._heading[k], scalar)

    @overload
    def project(self, e: float, n: float) -> float: ...
    @overload
    def project(self, e: npt.ArrayLike, n: npt.ArrayLike) -> Any: ...
    def project(self, e: Any, n: Any) -> Any:
        """Path position of the polyline point closest to ``(e, n)`` (vectorised)."""
        if type(e) in _SCALAR and type(n) in _SCALAR:
            return self._py_project(float(e), float(n)) - self._s0
        scalar = np.ndim(e) == 0 and np.ndim(n) == 0
        ee, nn = np.broadcast_arrays(np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64))
        return _as_out(self._project_s(ee, nn) - self._s0, scalar)

    def _py_segment(self, s: float) -> int:
        """Index of the segment holding arc length ``s`` (the first / last one beyond the ends)."""
        ss = self._py_s
        last = len(self._py_seg) - 1
        for k in range(1, last + 1):
            if s < ss[k]:
                return k - 1
        return last

    def _py_project(self, e: float, n: float) -> float:
        """:meth:`_project_s` of one point, in plain floats (the same rule, the same result)."""
        best_d2, best_s = math.inf, 0.0
        pts, seg, lens, ss = self._py_pts, self._py_seg, self._py_len, self._py_s
        last = len(seg) - 1
        for k in range(last + 1):
            (ae, an), (de, dn), ln = pts[k], seg[k], lens[k]
            pe, pn = e - ae, n - an
            t_raw = (pe * de + pn * dn) / (ln * ln)
            t = 0.0 if t_raw < 0.0 else (1.0 if t_raw > 1.0 else t_raw)
            qe, qn = pe - t * de, pn - t * dn
            d2 = qe * qe + qn * qn
            if d2 < best_d2:
                best_d2 = d2
                if k == 0 and t_raw < 0.0:
                    best_s = t_raw * ln
                elif k == last and t_raw > 1.0:
                    best_s = ss[-2] + t_raw * ln
                else:
                    best_s = ss[k] + t * ln
        return best_s

    @property
    def start(self) -> float:
        """Path position of the first polyline point."""
        return -self._s0

    @property
    def end(self) -> float:
        """Path position of the last polyline point."""
        return self.length - self._s0

    def __repr__(self) -> str:
        return (
            f"Path({self.name!r}, length={self.length:.2f}, ca_entry={self.ca_entry:.3f}, ca_exit={self.ca_exit:.3f})"
        )


def _num(source: str, key: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise IntersectionError(source, key, f"expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise IntersectionError(source, key, f"not finite: {value!r}")
    if positive and x <= 0:
        raise IntersectionError(source, key, f"must be > 0, got {value!r}")
    return x


def _mapping(source: str, key: str, value: Any) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise IntersectionError(source, key, f"expected a mapping, got {type(value).__name__}")
    return value


def _points(source: str, key: str, value: Any, min_points: int) -> FloatArray:
    if not isinstance(value, list | tuple) or len(value) < min_points:
        raise IntersectionError(source, key, f"expected a list of at least {min_points} [x, y] points")
    out = np.empty((len(value), 2), dtype=np.float64)
    for i, pt in enumerate(value):
        if not isinstance(pt, list | tuple) or len(pt) != 2:
            raise IntersectionError(source, f"{key}[{i}]", f"expected a [x, y] pair, got {pt!r}")
        out[i, 0] = _num(source, f"{key}[{i}][0]", pt[0])
        out[i, 1] = _num(source, f"{key}[{i}][1]", pt[1])
    return out


class Intersection:
    """An intersection: centre, cooperation zone, conflict area and approach paths (see module doc)."""

    def __init__(
        self,
        name: str,
        centre: Geodetic,
        r_cz: float,
        conflict_area: npt.ArrayLike,
        paths: Mapping[str, npt.ArrayLike] | None = None,
        *,
        source: str = "<intersection>",
    ) -> None:
        self.name = name
        self.centre = Geodetic(*centre)
        self._frame = _LocalFrame(self.centre.lat, self.centre.lon, self.centre.alt)
        self.r_cz = float(r_cz)
        self.source = source
        self.conflict_area: FloatArray = np.asarray(conflict_area, dtype=np.float64)
        self.paths: dict[str, Path] = {}
        for pname, enu in (paths or {}).items():
            try:
                self.paths[pname] = Path(pname, enu, self.conflict_area)
            except ValueError as exc:
                raise IntersectionError(source, f"paths.{pname}", str(exc)) from exc

    # -- loading ------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | FsPath) -> Intersection:
        """Load and validate an intersection YAML file."""
        return cls.from_dict(read_yaml(path, IntersectionError), source=str(path))

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "<dict>") -> Intersection:
        """Build and validate an intersection from a parsed mapping (same layout as the file)."""
        d = _mapping(source, "<root>", d)
        for key in ("name", "centre", "cooperation_zone_radius", "conflict_area", "paths"):
            if key not in d:
                raise IntersectionError(source, key, "missing")
        unknown = set(d) - {"name", "centre", "cooperation_zone_radius", "conflict_area", "paths"}
        if unknown:
            raise IntersectionError(source, sorted(unknown)[0], "unknown key")
        name = d["name"]
        if not isinstance(name, str) or not name:
            raise IntersectionError(source, "name", f"expected a non-empty string, got {name!r}")
        c = _mapping(source, "centre", d["centre"])
        for key in ("lat", "lon"):
            if key not in c:
                raise IntersectionError(source, f"centre.{key}", "missing")
        lat = _num(source, "centre.lat", c["lat"])
        lon = _num(source, "centre.lon", c["lon"])
        alt = _num(source, "centre.alt", c.get("alt", 0.0))
        if not -90.0 <= lat <= 90.0:
            raise IntersectionError(source, "centre.lat", f"out of range: {lat}")
        if not -180.0 <= lon <= 180.0:
            raise IntersectionError(source, "centre.lon", f"out of range: {lon}")
        r_cz = _num(source, "cooperation_zone_radius", d["cooperation_zone_radius"], positive=True)
        ca = _mapping(source, "conflict_area", d["conflict_area"])
        if ("length" in ca) == ("polygon" in ca):
            raise IntersectionError(source, "conflict_area", "needs exactly one of 'length' or 'polygon'")
        if "length" in ca:
            polygon = square_polygon(_num(source, "conflict_area.length", ca["length"], positive=True))
        else:
            polygon = _points(source, "conflict_area.polygon", ca["polygon"], 3)
            x, y = polygon[:, 0], polygon[:, 1]
            area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
            if abs(area) < _EPS:
                raise IntersectionError(source, "conflict_area.polygon", "degenerate (zero area)")
        raw_paths = _mapping(source, "paths", d["paths"])
        if not raw_paths:
            raise IntersectionError(source, "paths", "no paths")
        centre = Geodetic(lat, lon, alt)
        inter = cls(d["name"], centre, r_cz, polygon, None, source=source)
        for pname, spec in raw_paths.items():
            key = f"paths.{pname}"
            spec = _mapping(source, key, spec)
            if ("enu" in spec) == ("wgs84" in spec):
                raise IntersectionError(source, key, "needs exactly one of 'enu' or 'wgs84'")
            if "enu" in spec:
                enu = _points(source, f"{key}.enu", spec["enu"], 2)
            else:
                ll = _points(source, f"{key}.wgs84", spec["wgs84"], 2)
                e, n = inter.to_enu(ll[:, 0], ll[:, 1])
                enu = np.column_stack([e, n])
            try:
                inter.paths[str(pname)] = Path(str(pname), enu, polygon)
            except ValueError as exc:
                raise IntersectionError(source, key, str(exc)) from exc
        log.debug("loaded intersection %s from %s with paths %s", name, source, list(inter.paths))
        return inter

    # -- coordinates --------------------------------------------------------------------------------
    @overload
    def to_enu(self, lat: float, lon: float, alt: float | None = None) -> tuple[float, float]: ...
    @overload
    def to_enu(self, lat: npt.ArrayLike, lon: npt.ArrayLike, alt: Any = None) -> tuple[Any, Any]: ...
    def to_enu(self, lat: Any, lon: Any, alt: Any = None) -> tuple[Any, Any]:
        """WGS84 -> local ENU ``(east, north)`` metres (altitude defaults to the centre's)."""
        if type(lat) in _SCALAR and type(lon) in _SCALAR and (alt is None or type(alt) in _SCALAR):
            return self._frame.enu(float(lat), float(lon), self.centre.alt if alt is None else float(alt))
        scalar = np.ndim(lat) == 0 and np.ndim(lon) == 0
        h = self.centre.alt if alt is None else alt
        e, n, _u = pymap3d.geodetic2enu(
            np.asarray(lat, dtype=np.float64),
            np.asarray(lon, dtype=np.float64),
            np.asarray(h, dtype=np.float64),
            self.centre.lat,
            self.centre.lon,
            self.centre.alt,
        )
        return _as_out(np.asarray(e), scalar), _as_out(np.asarray(n), scalar)

    @overload
    def to_wgs84(self, e: float, n: float, u: float = 0.0) -> tuple[float, float]: ...
    @overload
    def to_wgs84(self, e: npt.ArrayLike, n: npt.ArrayLike, u: Any = 0.0) -> tuple[Any, Any]: ...
    def to_wgs84(self, e: Any, n: Any, u: Any = 0.0) -> tuple[Any, Any]:
        """Local ENU ``(east, north[, up])`` metres -> WGS84 ``(lat, lon)`` degrees."""
        if type(e) in _SCALAR and type(n) in _SCALAR and type(u) in _SCALAR:
            return self._frame.geodetic(float(e), float(n), float(u))
        scalar = np.ndim(e) == 0 and np.ndim(n) == 0
        lat, lon, _h = pymap3d.enu2geodetic(
            np.asarray(e, dtype=np.float64),
            np.asarray(n, dtype=np.float64),
            np.asarray(u, dtype=np.float64),
            self.centre.lat,
            self.centre.lon,
            self.centre.alt,
        )
        return _as_out(np.asarray(lat), scalar), _as_out(np.asarray(lon), scalar)

    def proximity(self, lat: Any, lon: Any) -> Any:
        """Straight-line (horizontal) distance from WGS84 position(s) to the centre, in metres."""
        e, n = self.to_enu(lat, lon)
        return np.hypot(e, n) if np.ndim(e) else math.hypot(e, n)

    def in_cooperation_zone(self, lat: Any, lon: Any) -> Any:
        """True where the proximity is within the cooperation-zone radius."""
        return self.proximity(lat, lon) <= self.r_cz

    def in_conflict_area(self, e: Any, n: Any) -> Any:
        """True where ENU point(s) lie inside (or on the boundary of) the conflict area."""
        res = point_in_polygon(e, n, self.conflict_area)
        return bool(res) if np.ndim(res) == 0 else res

    @property
    def conflict_area_m2(self) -> float:
        x, y = self.conflict_area[:, 0], self.conflict_area[:, 1]
        return abs(0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))

    # -- paths --------------------------------------------------------------------------------------
    def path(self, name: str) -> Path:
        """The approach path called ``name``."""
        try:
            return self.paths[name]
        except KeyError:
            raise IntersectionError(self.source, f"paths.{name}", "no such path") from None

    def path_position(self, path_name: str, lat: Any, lon: Any) -> Any:
        """Path position along ``path_name`` of the WGS84 position(s) (closest polyline point)."""
        e, n = self.to_enu(lat, lon)
        return self.path(path_name).project(e, n)

    def wgs84_at(self, path_name: str, p: Any) -> tuple[Any, Any]:
        """WGS84 ``(lat, lon)`` of path position(s) ``p`` along ``path_name``."""
        e, n = self.path(path_name).position_at(p)
        return self.to_wgs84(e, n)

    def __repr__(self) -> str:
        return f"Intersection({self.name!r}, centre={tuple(self.centre)}, r_cz={self.r_cz}, paths={list(self.paths)})"
