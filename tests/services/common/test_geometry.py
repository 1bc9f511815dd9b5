"""Intersection geometry: ENU conversion, path positions, projection, conflict-area bounds, validation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from services.common.geometry import Intersection, IntersectionError, square_polygon
from services.common.geometry import Path as GPath

REPO = Path(__file__).resolve().parents[3]
FILE = REPO / "scenarios" / "astazero-intersection.yaml"


@pytest.fixture(scope="module")
def inter() -> Intersection:
    return Intersection.load(FILE)


def base_dict() -> dict:
    return {
        "name": "t",
        "centre": {"lat": 57.783, "lon": 12.78, "alt": 0.0},
        "cooperation_zone_radius": 300.0,
        "conflict_area": {"length": 15.33},
        "paths": {"sn": {"enu": [[0, -400], [0, 400]]}, "we": {"enu": [[-400, 0], [400, 0]]}},
    }


def test_file_loads(inter: Intersection) -> None:
    assert inter.name == "astazero"
    assert inter.centre == (57.783, 12.78, 0.0)
    assert inter.r_cz == 300.0
    assert set(inter.paths) == {"south_north", "west_east", "north_south"}
    assert inter.conflict_area_m2 == pytest.approx(15.33**2)  # 235 m^2


def test_enu_round_trip(inter: Intersection) -> None:
    rng = np.random.default_rng(3)
    e = rng.uniform(-500, 500, 50)
    n = rng.uniform(-500, 500, 50)
    lat, lon = inter.to_wgs84(e, n)
    e2, n2 = inter.to_enu(lat, lon)
    np.testing.assert_allclose(e2, e, atol=1e-6)
    np.testing.assert_allclose(n2, n, atol=1e-6)
    # scalar in, scalar out; the centre maps to the origin
    e0, n0 = inter.to_enu(57.783, 12.78)
    assert isinstance(e0, float) and abs(e0) < 1e-9 and abs(n0) < 1e-9
    # 100 m north is ~0.000898 deg of latitude (1 deg ~ 111.3 km at 57.8 N)
    lat_n, lon_n = inter.to_wgs84(0.0, 100.0)
    assert lat_n - 57.783 == pytest.approx(100.0 / 111_330.0, rel=5e-3)
    assert lon_n == pytest.approx(12.78, abs=1e-9)


def test_proximity(inter: Intersection) -> None:
    lat, lon = inter.to_wgs84(30.0, 40.0)
    assert inter.proximity(lat, lon) == pytest.approx(50.0, abs=1e-3)
    lats, lons = inter.to_wgs84(np.array([0.0, 300.0]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(inter.proximity(lats, lons), [0.0, 300.0], atol=1e-3)


def test_path_position_sign_and_value(inter: Intersection) -> None:
    sn = inter.path("south_north")
    assert sn.length == pytest.approx(800.0)
    assert sn.position_at(-220.0) == pytest.approx((0.0, -220.0))
    assert sn.position_at(50.0) == pytest.approx((0.0, 50.0))
    ns = inter.path("north_south")  # driving south: approaching from the north
    assert ns.position_at(-220.0) == pytest.approx((0.0, 220.0))
    assert ns.project(0.0, 220.0) == pytest.approx(-220.0)
    assert ns.project(0.0, -10.0) == pytest.approx(10.0)  # past the centre: positive
    lat, lon = inter.to_wgs84(0.0, -220.0)
    assert inter.path_position("south_north", lat, lon) == pytest.approx(-220.0, abs=1e-3)
    assert inter.path_position("north_south", lat, lon) == pytest.approx(220.0, abs=1e-3)


def test_heading(inter: Intersection) -> None:
    assert inter.path("south_north").heading_at(-100.0) == pytest.approx(0.0)
    assert inter.path("west_east").heading_at(-100.0) == pytest.approx(math.pi / 2)
    assert abs(inter.path("north_south").heading_at(0.0)) == pytest.approx(math.pi)


def test_projection_vectorised_and_off_path(inter: Intersection) -> None:
    we = inter.path("west_east")
    p = we.project(np.array([-100.0, 20.0, 5.0]), np.array([3.0, -4.0, 50.0]))
    np.testing.assert_allclose(p, [-100.0, 20.0, 5.0])
    # beyond the end of the polyline: extrapolated along the last segment
    assert we.project(450.0, 0.0) == pytest.approx(450.0)
    assert we.position_at(-450.0) == pytest.approx((-450.0, 0.0))


def test_ca_entry_exit_square(inter: Intersection) -> None:
    for name in inter.paths:
        pth = inter.path(name)
        assert pth.ca_entry == pytest.approx(-7.665)
        assert pth.ca_exit == pytest.approx(7.665)


def test_bent_path_origin_and_bounds() -> None:
    # an L-shaped path: north along e=0 from (0,-100) to (0,0), then east to (100, 0)
    pth = GPath("L", [[0, -100], [0, 0], [100, 0]], square_polygon(10.0))
    assert pth.length == pytest.approx(200.0)
    assert pth.start == pytest.approx(-100.0) and pth.end == pytest.approx(100.0)
    assert pth.position_at(50.0) == pytest.approx((50.0, 0.0))
    assert pth.heading_at(-5.0) == pytest.approx(0.0)
    assert pth.heading_at(5.0) == pytest.approx(math.pi / 2)
    assert (pth.ca_entry, pth.ca_exit) == pytest.approx((-5.0, 5.0))
    assert pth.project(50.0, 3.0) == pytest.approx(50.0)


def test_offset_path_origin_is_closest_point() -> None:
    # a straight path passing 2 m east of the centre: p = 0 at (2, 0)
    d = base_dict()
    d["paths"] = {"x": {"enu": [[2, -100], [2, 100]]}}
    pth = Intersection.from_dict(d).path("x")
    assert pth.position_at(0.0) == pytest.approx((2.0, 0.0))
    assert (pth.ca_entry, pth.ca_exit) == pytest.approx((-7.665, 7.665))


def test_polygon_conflict_area_and_wgs84_path(inter: Intersection) -> None:
    d = base_dict()
    d["conflict_area"] = {"polygon": [[-5, -10], [5, -10], [5, 10], [-5, 10]]}
    lat, lon = inter.to_wgs84(np.array([0.0, 0.0]), np.array([-400.0, 400.0]))
    d["paths"] = {"sn": {"wgs84": [[float(lat[0]), float(lon[0])], [float(lat[1]), float(lon[1])]]}}
    i2 = Intersection.from_dict(d)
    pth = i2.path("sn")
    assert pth.ca_entry == pytest.approx(-10.0, abs=1e-3)
    assert pth.ca_exit == pytest.approx(10.0, abs=1e-3)
    assert i2.in_conflict_area(0.0, 9.0) and not i2.in_conflict_area(6.0, 0.0)


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d.pop("centre"), "centre"),
        (lambda d: d["centre"].pop("lat"), "centre.lat"),
        (lambda d: d["centre"].__setitem__("lat", "north"), "centre.lat"),
        (lambda d: d["centre"].__setitem__("lat", 95.0), "centre.lat"),
        (lambda d: d.__setitem__("cooperation_zone_radius", -1), "cooperation_zone_radius"),
        (
            lambda d: d.__setitem__("conflict_area", {"length": 10, "polygon": [[0, 0], [1, 0], [0, 1]]}),
            "conflict_area",
        ),
        (lambda d: d.__setitem__("conflict_area", {"polygon": [[0, 0], [1, 1], [2, 2]]}), "conflict_area.polygon"),
        (lambda d: d.__setitem__("paths", {}), "paths"),
        (lambda d: d["paths"].__setitem__("bad", {"enu": [[0, 0]]}), "paths.bad.enu"),
        (lambda d: d["paths"].__setitem__("bad", {"enu": [[0, 0], [1]]}), "paths.bad.enu[1]"),
        (lambda d: d["paths"].__setitem__("far", {"enu": [[100, -400], [100, 400]]}), "paths.far"),
        (lambda d: d["paths"].__setitem__("both", {"enu": [[0, 0], [1, 1]], "wgs84": []}), "paths.both"),
        (lambda d: d.__setitem__("extra", 1), "extra"),
    ],
)
def test_bad_dicts(mutate, key: str) -> None:  # type: ignore[no-untyped-def]
    d = base_dict()
    mutate(d)
    with pytest.raises(IntersectionError) as exc:
        Intersection.from_dict(d, source="bad.yaml")
    assert isinstance(exc.value, ValueError)
    assert exc.value.key == key
    assert "bad.yaml" in str(exc.value) and key in str(exc.value)


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(IntersectionError, match="missing.yaml"):
        Intersection.load(tmp_path / "missing.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("name: [unclosed\n")
    with pytest.raises(IntersectionError, match="broken.yaml"):
        Intersection.load(broken)
    no_paths = tmp_path / "nopaths.yaml"
    d = base_dict()
    del d["paths"]
    no_paths.write_text(yaml.safe_dump(d))
    with pytest.raises(IntersectionError) as exc:
        Intersection.load(no_paths)
    assert exc.value.key == "paths" and "nopaths.yaml" in str(exc.value)
    with pytest.raises(IntersectionError, match="no such path"):
        Intersection.from_dict(base_dict()).path("nowhere")


# --- the scalar fast paths agree with pymap3d and with the vectorised paths -----------------------------
def test_scalar_conversions_agree_with_pymap3d_to_a_micrometre() -> None:
    import pymap3d

    inter = Intersection.load(REPO / "scenarios" / "astazero-intersection.yaml")
    c = inter.centre
    rng = np.random.default_rng(3)
    for e, n, u in rng.uniform(-2000, 2000, size=(200, 3)) * [1, 1, 0.05]:
        lat, lon, _ = pymap3d.enu2geodetic(e, n, u, c.lat, c.lon, c.alt)
        got = inter.to_wgs84(float(e), float(n), float(u))
        assert abs(got[0] - float(lat)) < 1e-11 and abs(got[1] - float(lon)) < 1e-11  # ~1 um
        ee, nn, _ = pymap3d.geodetic2enu(float(lat), float(lon), c.alt, c.lat, c.lon, c.alt)
        got_e, got_n = inter.to_enu(float(lat), float(lon))
        assert abs(got_e - float(ee)) < 1e-6 and abs(got_n - float(nn)) < 1e-6


def test_scalar_path_functions_agree_with_the_vectorised_ones() -> None:
    inter = Intersection.load(REPO / "scenarios" / "astazero-intersection.yaml")
    rng = np.random.default_rng(4)
    bent = GPath("bent", [[0.0, -300.0], [0.0, -20.0], [20.0, 0.0], [300.0, 0.0]])
    for path in [*inter.paths.values(), bent]:
        pts = rng.uniform(-500, 500, size=(300, 2))
        vec = path.project(pts[:, 0], pts[:, 1])
        for (e, n), want in zip(pts, vec, strict=True):
            assert path.project(float(e), float(n)) == pytest.approx(float(want), abs=1e-9)
        ps = rng.uniform(-450, 450, size=200)
        ve, vn = path.position_at(ps)
        vh = path.heading_at(ps)
        for p, e, n, h in zip(ps, ve, vn, vh, strict=True):
            se, sn = path.position_at(float(p))
            assert (se, sn) == (pytest.approx(float(e), abs=1e-9), pytest.approx(float(n), abs=1e-9))
            assert path.heading_at(float(p)) == pytest.approx(float(h), abs=1e-12)
