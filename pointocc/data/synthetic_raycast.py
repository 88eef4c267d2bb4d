"""The simulated LiDAR of a synthetic scene: a spinning multi-beam sensor.

`_scan` casts every ray, keeps the nearest hit among the solids (`_hit_boxes`, `_hit_cylinders`,
`_hit_ellipsoids`, each tested only against the rays its bounding cylinder spans) and the ground
(`_hit_ground`), then adds range noise, dropout and intensity noise.
"""

from __future__ import annotations

import numpy as np

from .synthetic_classes import _INTENSITY, _MARKING_INTENSITY, DRIVEABLE_SURFACE
from .synthetic_layout import _Solids
from .synthetic_streets import _Street

#: Elevation of the lowest and highest beam of the HDL-32E that nuScenes uses (degrees).
BEAM_ELEVATION_RANGE_DEG = (-30.67, 10.67)
SENSOR_HEIGHT = 1.84


def _scan(
    rng: np.random.Generator,
    street: _Street,
    solids: _Solids,
    beams: int,
    steps: int,
    max_range: float,
    range_noise: float,
    dropout: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Cast every ray, keep the nearest hit, add noise and dropout.

    Returns:
        points float32 [N, 5] in firing order, labels uint8 [N].
    """
    elev = np.radians(np.linspace(*BEAM_ELEVATION_RANGE_DEG, beams))
    step = 2.0 * np.pi / steps
    az0 = -np.pi + rng.uniform(0.0, step)  # the spin phase differs from frame to frame
    az = az0 + step * np.arange(steps)
    dirs = np.empty((beams, steps, 3))
    dirs[..., 0] = np.cos(elev)[:, None] * np.cos(az)[None, :]
    dirs[..., 1] = np.cos(elev)[:, None] * np.sin(az)[None, :]
    dirs[..., 2] = np.sin(elev)[:, None]
    dirs = dirs.reshape(-1, 3)  # ray r = beam * steps + azimuth index

    best_t = np.full(len(dirs), np.inf)
    best_cls = np.zeros(len(dirs), np.uint8)
    best_int = np.zeros(len(dirs))
    kinds = (
        (solids.boxes, solids.box_cls, solids.box_int, _box_bounds, _hit_boxes),
        (solids.cylinders, solids.cyl_cls, solids.cyl_int, _cyl_bounds, _hit_cylinders),
        (solids.ellipsoids, solids.ell_cls, solids.ell_int, _ell_bounds, _hit_ellipsoids),
    )
    hits = []
    for params, cls, inten, bounds, hit in kinds:
        if not len(params):
            continue
        prim, ray = _candidates(bounds(params), elev, az0, steps, max_range)
        t = hit(dirs[ray], params[prim])
        ok = np.isfinite(t)
        prim, ray, t = prim[ok], ray[ok], t[ok]
        np.minimum.at(best_t, ray, t)
        hits.append((ray, t, cls[prim], inten[prim]))
    for ray, t, cls, inten in hits:
        win = t == best_t[ray]
        best_cls[ray[win]] = cls[win]
        best_int[ray[win]] = inten[win]

    t_ground, cls_ground, int_ground = _hit_ground(street, dirs, best_t, max_range)
    nearer = t_ground < best_t
    best_t[nearer] = t_ground[nearer]
    best_cls[nearer] = cls_ground[nearer]
    best_int[nearer] = int_ground[nearer]

    rays = np.flatnonzero(np.isfinite(best_t))
    t = best_t[rays] + rng.normal(0.0, range_noise, len(rays))
    lost = rng.random(len(rays)) < dropout * (0.7 + 1.5 * (t / max_range) ** 2)
    keep = ~lost & (t > 0.5) & (t <= max_range)
    rays, t = rays[keep], t[keep]
    inten = best_int[rays] * rng.lognormal(0.0, 0.25, len(rays)) + rng.normal(0, 1.0, len(rays))

    beam, k = np.divmod(rays, steps)
    order = np.argsort(k * beams + beam, kind="stable")  # firing order, like a .pcd.bin
    points = np.empty((len(rays), 5), np.float32)
    points[:, :3] = dirs[rays] * t[:, None]
    points[:, 3] = np.clip(np.round(inten), 0, 255)
    points[:, 4] = beam
    return points[order], best_cls[rays][order]


def _box_bounds(p: np.ndarray) -> np.ndarray:
    """[M, 5] (cx, cy, xy radius, z0, z1) of boxes."""
    return np.stack(
        [p[:, 0], p[:, 1], np.hypot(p[:, 3], p[:, 4]), p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]], 1
    )


def _cyl_bounds(p: np.ndarray) -> np.ndarray:
    return np.stack([p[:, 0], p[:, 1], p[:, 4], p[:, 2], p[:, 3]], 1)


def _ell_bounds(p: np.ndarray) -> np.ndarray:
    radius = np.maximum(p[:, 3], p[:, 4])
    return np.stack([p[:, 0], p[:, 1], radius, p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]], 1)


def _candidates(
    bounds: np.ndarray, elev: np.ndarray, az0: float, steps: int, max_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """(primitive, ray) pairs whose ray passes through the primitive's bounding cylinder's view.

    Each primitive is tested only against the beams and azimuths its bounding cylinder spans,
    which cuts the work from all rays x all primitives to a few hundred thousand pairs.
    """
    step = 2.0 * np.pi / steps
    cx, cy, r, z0, z1 = bounds.T
    rho = np.hypot(cx, cy)
    near = np.maximum(rho - r, 1e-3)
    far = rho + r
    inside = rho <= r
    emin = np.where(z0 < 0, np.arctan2(z0, near), np.arctan2(z0, far))
    emax = np.where(z1 > 0, np.arctan2(z1, near), np.arctan2(z1, far))
    b0 = np.searchsorted(elev, emin - 1e-6, "left")
    nb = np.searchsorted(elev, emax + 1e-6, "right") - b0
    half = np.arcsin(np.clip(r / np.maximum(rho, 1e-9), 0.0, 1.0)) + step
    centre = np.arctan2(cy, cx)
    k0 = np.floor((centre - half - az0) / step).astype(np.int64)
    na = np.ceil((centre + half - az0) / step).astype(np.int64) - k0 + 1
    full = inside | (na >= steps)
    k0 = np.where(full, 0, k0)
    na = np.where(full, steps, na)
    counts = np.where(near < max_range, nb * na, 0)
    prim = np.repeat(np.arange(len(bounds)), counts)
    local = np.arange(len(prim)) - np.repeat(np.cumsum(counts) - counts, counts)
    beam = b0[prim] + local // na[prim]
    k = (k0[prim] + local % na[prim]) % steps
    return prim, beam * steps + k


def _hit_boxes(d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Entry distance of rays from the origin into yaw-rotated boxes (slab method), inf if none.

    Args:
        d: [P, 3] unit ray directions.
        p: [P, 7] boxes (cx, cy, cz, half length, half width, half height, yaw).
    """
    c, s = np.cos(p[:, 6]), np.sin(p[:, 6])
    # The ray origin (the sensor) and direction expressed in the box frame.
    o = np.stack([-(c * p[:, 0] + s * p[:, 1]), s * p[:, 0] - c * p[:, 1], -p[:, 2]], 1)
    dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    t1 = (-p[:, 3:6] - o) / dl
    t2 = (p[:, 3:6] - o) / dl
    t_in = np.minimum(t1, t2).max(1)
    t_out = np.maximum(t1, t2).min(1)
    return np.where((t_in <= t_out) & (t_in > 0), t_in, np.inf)


def _hit_cylinders(d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Entry distance into vertical cylinders [P, 5] (cx, cy, z0, z1, r): side wall or caps."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = -(p[:, 0] * d[:, 0] + p[:, 1] * d[:, 1])
    c = p[:, 0] ** 2 + p[:, 1] ** 2 - p[:, 4] ** 2
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    z = t_side * d[:, 2]
    ok = (disc >= 0) & (a > 1e-12) & (t_side > 0) & (z >= p[:, 2]) & (z <= p[:, 3])
    best = np.where(ok, t_side, np.inf)
    dz = np.where(np.abs(d[:, 2]) < 1e-12, 1e-12, d[:, 2])
    # A ray can only enter through the cap that faces it: the bottom going up, the top going down.
    for cap, facing in ((p[:, 2], dz > 0), (p[:, 3], dz < 0)):
        t = cap / dz
        inside = (t * d[:, 0] - p[:, 0]) ** 2 + (t * d[:, 1] - p[:, 1]) ** 2 <= p[:, 4] ** 2
        best = np.where(facing & inside & (t > 0) & (t < best), t, best)
    return best


def _hit_ellipsoids(d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Entry distance into axis-aligned ellipsoids [P, 6] (cx, cy, cz, rx, ry, rz)."""
    o = -p[:, :3] / p[:, 3:6]
    dl = d / p[:, 3:6]
    a = (dl * dl).sum(1)
    b = (o * dl).sum(1)
    c = (o * o).sum(1) - 1.0
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _hit_ground(
    street: _Street, dirs: np.ndarray, blocked: np.ndarray, max_range: float, samples: int = 16
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First crossing of downward rays with the ground height field.

    The ground lies between the road level and `street.top`, so each downward ray meets it
    between the distances where it crosses those two heights: march that interval in `samples`
    steps, then bisect the first step that ends below ground.

    Returns:
        (t [R] (inf where no hit before `blocked` or max_range), class uint8 [R], intensity [R]).
    """
    n = len(dirs)
    t_hit = np.full(n, np.inf)
    cls = np.zeros(n, np.uint8)
    inten = np.zeros(n)
    dz = dirs[:, 2]
    with np.errstate(divide="ignore"):
        t_top = np.where(dz < 0, (street.top + 1e-3) / dz, np.inf)
    rays = np.flatnonzero((t_top < blocked) & (t_top < max_range + 1.0))
    if not len(rays):
        return t_hit, cls, inten
    d = dirs[rays]
    lo = t_top[rays]
    hi = (street.road_z - 1e-3) / d[:, 2]  # below road level: surely under the ground
    frac = np.linspace(0.0, 1.0, samples)
    t = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
    height, _ = street.ground(d[:, None, 0] * t, d[:, None, 1] * t)
    first = np.argmax(d[:, None, 2] * t <= height, axis=1)
    lo = np.take_along_axis(t, np.maximum(first - 1, 0)[:, None], 1)[:, 0]
    hi = np.take_along_axis(t, first[:, None], 1)[:, 0]
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        below = d[:, 2] * mid <= street.ground(d[:, 0] * mid, d[:, 1] * mid)[0]
        hi = np.where(below, mid, hi)
        lo = np.where(below, lo, mid)
    x, y = d[:, 0] * hi, d[:, 1] * hi
    _, ground_cls = street.ground(x, y)
    base = _INTENSITY[ground_cls]
    base = np.where(
        street.marking(x, y) & (ground_cls == DRIVEABLE_SURFACE), _MARKING_INTENSITY, base
    )
    hit = hi < blocked[rays]
    t_hit[rays[hit]] = hi[hit]
    cls[rays[hit]] = ground_cls[hit]
    inten[rays[hit]] = base[hit]
    return t_hit, cls, inten
