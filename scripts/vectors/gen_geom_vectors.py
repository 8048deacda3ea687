#!/usr/bin/env python3
"""Generate the test vectors of mapdelta-geom from independent implementations.

Writes (small JSON files, committed):
  crates/geom/tests/data/geodesy_pymap3d.json  WGS84 geodetic <-> ECEF, ENU, NED (pymap3d)
  crates/geom/tests/data/camera_opencv.json    pixel + d(pixel)/d(point_in_cam) for COLMAP
                                               models, from cv2.projectPoints (pinhole/Brown
                                               family, FULL_OPENCV rational, thin prism) and
                                               cv2.fisheye.projectPoints (fisheye family)

Usage: python3 scripts/vectors/gen_geom_vectors.py   (from the repository root; deterministic, seed 20261214)
Needs: numpy, pymap3d, opencv-python-headless (see scripts/ci/requirements.txt).

Pixel convention: COLMAP's principal point already includes the half-pixel shift (first pixel
centre = (0.5, 0.5)); OpenCV evaluates the same formula u = fx * x_d + cx, so the same cx, cy are
passed to both and the formula outputs compared directly.

Jacobians: with rvec = 0 and tvec = 0 the camera point equals the object point, and OpenCV's
d(pixel)/d(tvec) columns are exactly d(pixel)/d(point_in_cam).
"""

import json
import math
import os
import sys

import cv2
import numpy as np
import pymap3d

SEED = 20261214
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT_DIR = os.path.join(ROOT, "crates", "geom", "tests", "data")

# Chimney fixture origin (../shared/fixtures/chimney/geo_origin.json).
ORIGIN = (30.2862, -97.7365, 180.0)


def geodesy_vectors(rng):
    ell = pymap3d.Ellipsoid.from_name("wgs84")
    cases = []
    special = [
        (0.0, 0.0, 0.0),
        (90.0, 0.0, 0.0),
        (-90.0, 45.0, 100.0),
        (89.999999, 10.0, 500.0),
        (-89.9999999, -170.0, -50.0),
        (0.0, 180.0, 0.0),
        (0.0, -90.0, 10000.0),
        (45.0, 45.0, -1000.0),
        (30.2862, -97.7365, 180.0),
        (30.2862, -97.7365, 35786000.0),  # geostationary altitude
        (-33.8688, 151.2093, 58.0),
        (64.1466, -21.9426, 20.0),
    ]
    pts = list(special)
    for _ in range(60):
        lat = float(np.degrees(np.arcsin(rng.uniform(-1.0, 1.0))))
        lon = float(rng.uniform(-180.0, 180.0))
        h = float(rng.choice([rng.uniform(-500.0, 9000.0), rng.uniform(0.0, 1.0e5)]))
        pts.append((lat, lon, h))
    for lat, lon, h in pts:
        x, y, z = pymap3d.geodetic2ecef(lat, lon, h, ell=ell, deg=True)
        cases.append({"lat_deg": lat, "lon_deg": lon, "h_ellipsoid_m": h, "ecef_m": [x, y, z]})

    # ECEF -> geodetic (pymap3d's inverse) on points that are not from a forward map.
    inverse = []
    for _ in range(40):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        radius = float(rng.uniform(6.30e6, 6.50e6))
        p = direction * radius
        lat, lon, h = pymap3d.ecef2geodetic(p[0], p[1], p[2], ell=ell, deg=True)
        inverse.append({"ecef_m": [float(c) for c in p], "lat_deg": float(lat),
                        "lon_deg": float(lon), "h_ellipsoid_m": float(h)})

    # Local frames at the fixture origin and at a second, high-latitude origin.
    local = []
    for origin in [ORIGIN, (61.2181, -149.9003, 40.0)]:
        lat0, lon0, h0 = origin
        for _ in range(25):
            # within a few km, and a few far points (tens of km)
            scale = float(rng.choice([50.0, 2000.0, 40000.0]))
            lat = lat0 + float(rng.uniform(-1, 1)) * scale / 111000.0
            lon = lon0 + float(rng.uniform(-1, 1)) * scale / 111000.0 / math.cos(math.radians(lat0))
            h = h0 + float(rng.uniform(-50.0, 500.0))
            e, n, u = pymap3d.geodetic2enu(lat, lon, h, lat0, lon0, h0, ell=ell, deg=True)
            nn, ee, dd = pymap3d.geodetic2ned(lat, lon, h, lat0, lon0, h0, ell=ell, deg=True)
            # ENU -> geodetic inverse on an independent ENU point
            e2, n2, u2 = (float(c) for c in rng.uniform(-3000.0, 3000.0, size=3))
            lat2, lon2, h2 = pymap3d.enu2geodetic(e2, n2, u2, lat0, lon0, h0, ell=ell, deg=True)
            local.append({
                "origin": {"lat_deg": lat0, "lon_deg": lon0, "h_ellipsoid_m": h0},
                "geodetic": {"lat_deg": lat, "lon_deg": lon, "h_ellipsoid_m": h},
                "enu_m": [float(e), float(n), float(u)],
                "ned_m": [float(nn), float(ee), float(dd)],
                "enu2_m": [e2, n2, u2],
                "geodetic2": {"lat_deg": float(lat2), "lon_deg": float(lon2),
                              "h_ellipsoid_m": float(h2)},
            })
    return {
        "generator": "scripts/vectors/gen_geom_vectors.py",
        "library": f"pymap3d {pymap3d.__version__}",
        "forward": cases,
        "inverse": inverse,
        "local": local,
    }


def random_points(rng, n, max_r):
    """Camera-frame points with normalised radius up to max_r, depth 0.5..20 m."""
    pts = []
    for _ in range(n):
        r = max_r * math.sqrt(rng.uniform(0.0, 1.0))
        phi = rng.uniform(-math.pi, math.pi)
        z = rng.uniform(0.5, 20.0)
        pts.append([r * math.cos(phi) * z, r * math.sin(phi) * z, z])
    pts.append([0.0, 0.0, 3.0])
    pts.append([1e-3, -2e-3, 1.0])
    return np.array(pts, dtype=np.float64)


def cv_pinhole(points, fx, fy, cx, cy, dist):
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    img, jac = cv2.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k,
                                 np.asarray(dist, dtype=np.float64))
    img = img.reshape(-1, 2)
    # jac: (2N) x (3 rvec + 3 tvec + 2 f + 2 c + ndist); tvec columns = d(pixel)/d(point).
    jt = jac[:, 3:6].reshape(-1, 2, 3)
    return img, jt


def cv_fisheye(points, fx, fy, cx, cy, k4):
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    img, jac = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros((3, 1)),
                                         np.zeros((3, 1)), k, np.asarray(k4, dtype=np.float64))
    img = img.reshape(-1, 2)
    # fisheye jacobian columns: f(2), c(2), k(4), om(3), T(3), alpha(1)
    jt = jac[:, 11:14].reshape(-1, 2, 3)
    return img, jt


def pack(model, width, height, params, points, img, jac, source):
    return {
        "model": model,
        "width_px": width,
        "height_px": height,
        "params": [float(p) for p in params],
        "source": source,
        "points_in_cam_m": points.tolist(),
        "pixels_px": img.tolist(),
        "jacobians": jac.tolist() if jac is not None else None,
    }


def camera_vectors(rng):
    out = []
    w, h = 1280, 720
    fx, fy, cx, cy = 1000.0, 1010.0, 641.3, 358.7

    pts = random_points(rng, 40, 0.9)
    img, jac = cv_pinhole(pts, 1000.0, 1000.0, cx, cy, [0, 0, 0, 0])
    out.append(pack("SIMPLE_PINHOLE", w, h, [1000.0, cx, cy], pts, img, jac, "cv2.projectPoints"))
    img, jac = cv_pinhole(pts, fx, fy, cx, cy, [0, 0, 0, 0])
    out.append(pack("PINHOLE", w, h, [fx, fy, cx, cy], pts, img, jac, "cv2.projectPoints"))

    # The fixture's SIMPLE_RADIAL camera, plus a positive-k one.
    for k in (-0.035, 0.08):
        pts = random_points(rng, 40, 0.9)
        img, jac = cv_pinhole(pts, 1000.0, 1000.0, cx, cy, [k, 0, 0, 0])
        out.append(pack("SIMPLE_RADIAL", w, h, [1000.0, cx, cy, k], pts, img, jac,
                        "cv2.projectPoints"))

    k1, k2 = -0.12, 0.03
    pts = random_points(rng, 40, 0.9)
    img, jac = cv_pinhole(pts, 1000.0, 1000.0, cx, cy, [k1, k2, 0, 0])
    out.append(pack("RADIAL", w, h, [1000.0, cx, cy, k1, k2], pts, img, jac, "cv2.projectPoints"))

    for dist in ([-0.21, 0.07, 1.3e-3, -8e-4], [0.05, -0.01, -2e-3, 1e-3]):
        pts = random_points(rng, 40, 0.9)
        img, jac = cv_pinhole(pts, fx, fy, cx, cy, dist)
        out.append(pack("OPENCV", w, h, [fx, fy, cx, cy] + list(dist), pts, img, jac,
                        "cv2.projectPoints"))

    # FULL_OPENCV = OpenCV's rational model, same coefficient order (k1,k2,p1,p2,k3,k4,k5,k6).
    dist = [-0.3, 0.12, 1e-3, -5e-4, -0.02, 0.05, 0.01, 0.002]
    pts = random_points(rng, 40, 0.9)
    img, jac = cv_pinhole(pts, fx, fy, cx, cy, dist)
    out.append(pack("FULL_OPENCV", w, h, [fx, fy, cx, cy] + dist, pts, img, jac,
                    "cv2.projectPoints (rational model)"))

    # Fisheye family: cv2.fisheye (k1..k4); SIMPLE_RADIAL_FISHEYE / RADIAL_FISHEYE are the
    # same mapping with the higher coefficients zero.
    ffx, ffy, fcx, fcy = 380.0, 381.5, 640.7, 360.2
    max_r = math.tan(math.radians(80.0))
    kf = [0.02, -0.008, 0.0015, -1e-4]
    pts = random_points(rng, 40, max_r)
    img, jac = cv_fisheye(pts, ffx, ffy, fcx, fcy, kf)
    out.append(pack("OPENCV_FISHEYE", w, h, [ffx, ffy, fcx, fcy] + kf, pts, img, jac,
                    "cv2.fisheye.projectPoints"))
    pts = random_points(rng, 40, max_r)
    img, jac = cv_fisheye(pts, ffx, ffx, fcx, fcy, [0.03, 0, 0, 0])
    out.append(pack("SIMPLE_RADIAL_FISHEYE", w, h, [ffx, fcx, fcy, 0.03], pts, img, jac,
                    "cv2.fisheye.projectPoints"))
    pts = random_points(rng, 40, max_r)
    img, jac = cv_fisheye(pts, ffx, ffx, fcx, fcy, [0.03, -0.004, 0, 0])
    out.append(pack("RADIAL_FISHEYE", w, h, [ffx, fcx, fcy, 0.03, -0.004], pts, img, jac,
                    "cv2.fisheye.projectPoints"))

    # THIN_PRISM_FISHEYE (COLMAP k4 = 0): COLMAP maps (u, v) -> theta / r (u, v) and then applies
    # OpenCV's radial + tangential + thin-prism terms (s1 = sx1, s3 = sy1, s2 = s4 = 0). Feed
    # cv2.projectPoints the equidistant-mapped points (z = 1); pixels only (the chain rule through
    # the pre-map is not OpenCV's).
    k1, k2, p1, p2, k3, sx1, sy1 = 0.015, -0.004, 4e-4, -3e-4, 5e-4, 1e-3, -6e-4
    pts = random_points(rng, 40, max_r)
    u = pts[:, 0] / pts[:, 2]
    v = pts[:, 1] / pts[:, 2]
    r = np.hypot(u, v)
    g = np.where(r > 1e-16, np.arctan(r) / np.maximum(r, 1e-300), 1.0)
    eq = np.stack([u * g, v * g, np.ones_like(u)], axis=1)
    cv_dist = [k1, k2, p1, p2, k3, 0.0, 0.0, 0.0, sx1, 0.0, sy1, 0.0]
    img, _ = cv_pinhole(eq, ffx, ffy, fcx, fcy, cv_dist)
    out.append(pack("THIN_PRISM_FISHEYE", w, h,
                    [ffx, ffy, fcx, fcy, k1, k2, p1, p2, k3, 0.0, sx1, sy1], pts, img, None,
                    "equidistant pre-map (numpy) + cv2.projectPoints thin-prism model"))
    return {
        "generator": "scripts/vectors/gen_geom_vectors.py",
        "library": f"opencv {cv2.__version__}",
        "cases": out,
    }


def main():
    rng = np.random.default_rng(SEED)
    os.makedirs(OUT_DIR, exist_ok=True)
    geo = geodesy_vectors(rng)
    cam = camera_vectors(rng)
    for name, data in [("geodesy_pymap3d.json", geo), ("camera_opencv.json", cam)]:
        path = os.path.join(OUT_DIR, name)
        with open(path, "w") as f:
            json.dump(data, f, indent=None, separators=(",", ":"))
            f.write("\n")
        print(f"wrote {os.path.relpath(path, ROOT)} ({os.path.getsize(path)} bytes)", file=sys.stderr)


if __name__ == "__main__":
    main()
