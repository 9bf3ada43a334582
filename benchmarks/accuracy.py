"""Registration accuracy on synthetic clouds with a known warp: ``tj.register`` against CPD.

Protocol (fixed before any score was looked at; the tuning set and the test set are disjoint):

* **Families** (base units metres; ``--units mm`` multiplies every coordinate by 1000):
  ``rope`` (3-D: a smooth random curve ~0.6 m long on a table, points on a 1 cm tube around
  it), ``towel`` (3-D: a 0.5 x 0.35 m sheet with 5 mm wrinkles, nearly flat), ``patch`` (3-D: a
  0.4 x 0.4 m height field with three 4-8 cm bumps), ``contour`` (2-D: a closed curve
  ``r = 0.2 (1 + sum_k a_k cos(k t + phi_k))``, k = 2..5, the shape family of the TPS-RPM / CPD
  2-D benchmarks).  Shapes come from the seed.
* **Warp**: a rotation about the vertical axis (|angle| < 0.35 rad) and, in 3-D, a tilt about a
  horizontal axis (< 0.1 rad), a translation (< 5 % of the diagonal), and four Gaussian bumps of
  amplitude 6 % and width 25 % of the source's bounding-box diagonal (``--warp gauss``, the
  default, the first family).
* **Second warp family** (``--warp barr``; fixed before any of its scores was seen): Barr's
  global deformations (A. Barr, "Global and local deformations of solid primitives", SIGGRAPH
  1984) - taper, then twist, then bend, about one axis - followed by *the same* rigid motion
  as the first family (the same random draws of the seed).  Why: the bumps are a sum of
  Gaussians, the prior of CPD's kernel, so a score on them alone favours one model; bending,
  twisting and tapering are what a rope, towel or sheet undergoes when a robot lifts, drapes
  or pinches it, and they are neither Gaussian sums nor thin-plate kernels (sines, cosines
  and products of the coordinates).  The frame: the origin is the source's box centre (as the
  rigid motion's), the axis ``a`` the principal axis of the source's horizontal coordinates
  (a rope's length, a towel's long side; for a near-round contour merely a fixed direction),
  ``s`` the coordinate along it, ``L`` the source's extent along it.  *Taper*: the
  coordinates across ``a`` scaled by ``1 + G s / L`` (one end gathered, as by a pinching
  hand); *twist* (3-D only: a planar twist is no deformation of the plane): the cross
  coordinates rotated about ``a`` by ``P s / L``; *bend*: the axis mapped onto a circular
  arc of total angle ``B`` (curvature ``B / L``, Barr's bend over the whole length, so the map
  is smooth everywhere) in the plane of ``a`` and a bend direction at a random angle about
  ``a`` (3-D: between lifting and pushing sideways; 2-D: in the plane).  The centre's cross
  section is fixed.  Amplitude: unit shapes ``B, P, G = sign * U(0.5, 1)`` from the seed,
  all scaled by one factor found by bisection so that the RMS non-rigid displacement of the
  source, ``|barr(x_i) - x_i|``, is ``U(4, 6) %`` of the source's diagonal (from the seed):
  the range of the first family's RMS bump displacement over the test sources (4.0-6.7 %,
  mean 5.0 %), so the two families move the points by comparable amounts.  The map is
  checked to be invertible on the source (bend angle ``|B s / L| < pi / 2``, taper factor
  above 0.5, the bend's radial factor ``1 - B q / L`` above 0.5; its Jacobian determinant is
  ``taper^(d-1) * radial``) and raises otherwise.  Everything else - shapes, noise, outliers,
  occlusion, score, floor, CPD settings, sets - is the first family's; only the warp changes.
  Result files of this family carry ``_barr`` in their names and ``warp`` in each row.
* **Test cloud**: the warped source points with Gaussian noise of 0.2 % of the diagonal (the
  protocol of the TPS-RPM and CPD papers: the points correspond, their order is shuffled);
  **occlusion** removes the fraction ``occ`` of them nearest to a random one (a missing chunk);
  **outliers** add ``out * (kept points)`` points uniform in the warped cloud's bounding box
  grown by 5 % of each side.
* **Score**: RMSE over *all* source points of ``f(x_i) - warp(x_i)`` (the occluded part
  included) as % of the warped source's bounding-box diagonal; wall time per registration.
  **Floor**: a TPS fit with the *known* correspondences ``x_i -> warp(x_i) + noise`` over the
  source points whose true image was not occluded (the best of six bends, 1e-5 to 1, in the unit
  box: an oracle choice).
* **Tuning set** (``--set tune``; the only set the defaults of ``register(method="auto")`` were
  chosen on): seeds 100+, conditions clean, 20 % outliers, 20 % occlusion, 5 % outliers + 20 %
  occlusion, n in {120, 250}, metres, one seed (v2: n in {120, 250, 600}, seeds 100-101; v3,
  round v5: v2 under both warp families).  **Test set** (``--set test``, the default): seeds 0+,
  conditions clean, 10 % outliers, 10 % occlusion, 10 % + 10 % ("hard"), n in {100, 500, 2000}
  (2000: one seed), metres and millimetres.
* **Methods**: ``register()`` with no argument (``auto``), the lfd algorithm with lfd defaults
  in the caller's units (``tps_rpm_bij``: what ``register()`` ran before), and with
  ``--cpd-python`` (an interpreter with pycpd and probreg) in a subprocess, CPD: pycpd
  deformable and rigid + deformable (``w = 0`` and ``w = 0.1``), probreg nonrigid and
  rigid + nonrigid (defaults; 2-D clouds embedded at z = 0 for probreg's 3-D rigid step).
  CPD gets each cloud normalised to zero mean and unit RMS radius (the CPD paper's
  normalisation) and its result mapped back, so its library defaults (``beta = 2``) are in
  the units they were designed for and CPD is unit-invariant.

``python benchmarks/accuracy.py [--set test|tune] [--cpd-python PY] [--quick]`` prints a table
and writes JSON and a Markdown table to ``--out`` (default ``benchmarks/results/accuracy``).
``--tune`` runs the tuning sweep over ``register()``'s ``"auto"`` hyper-parameters on the tuning set
(``--refine``, ``--v2``: later rounds; ``--v3 [--candidates i,j]``: the designed list
``V3_CANDIDATES`` on tuning set v2; ``--v4``: ``V4_CANDIDATES``, the rigid first stage;
``--v5 --warp gauss|barr``: ``V5_CANDIDATES``, the final bend, on tuning set v3 = tuning set v2
under both warp families, one family a process, joined by ``--v5-combine``; ``--v6``: the
number of annealing iterations, likewise, ``--v6-combine``);
``--buckets`` counts compiles over a stream of sizes (``--bucket-rule coarse``: the source
padded like the target; ``--bucket-timing``: interleaved warm times of the rules);
``--cost`` times the default against the v3 defaults; ``--families``, ``--conditions``,
``--units`` select test cells; ``--merge`` joins the rows of several result files into one
table; :func:`model_floors` gives the oracle TPS and Gaussian-kernel fits (``--model-floors``:
their table over the test cases); ``--warp barr`` selects the second warp family;
:func:`ablation` compares ``register()``'s defaults with one override (a diagnosis).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

FAMILIES = ("rope", "towel", "patch", "contour")
TEST_CONDITIONS = {"clean": (0.0, 0.0), "outliers": (0.1, 0.0), "occlusion": (0.0, 0.1),
                   "hard": (0.1, 0.1)}
TUNE_CONDITIONS = {"clean": (0.0, 0.0), "outliers": (0.2, 0.0), "occlusion": (0.0, 0.2),
                   "hard": (0.05, 0.2)}
NOISE = 0.002  # of the diagonal


# ---- shapes ---------------------------------------------------------------------------------
def _sample_curve(curve, n, rng, dense=4000):
    t = np.linspace(0.0, 1.0, dense)
    pts = curve(t)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)]) / np.sum(seg)
    return curve(np.interp(rng.uniform(size=n), arc, t))


def shape_params(family, seed):
    rng = np.random.default_rng(10_000 + seed)
    if family == "rope":
        return dict(k=rng.uniform(0.8, 1.8, 2), phi=rng.uniform(0, 2 * np.pi, 3),
                    amp=rng.uniform(0.06, 0.14, 2))
    if family == "towel":
        return dict(k=rng.uniform(2.0, 5.0, 2), phi=rng.uniform(0, 2 * np.pi, 2))
    if family == "patch":
        return dict(c=rng.uniform(-0.15, 0.15, (3, 2)), h=rng.uniform(0.04, 0.08, 3)
                    * rng.choice([-1, 1], 3), w=rng.uniform(0.06, 0.12, 3))
    if family == "contour":
        return dict(a=rng.uniform(0.02, 0.12, 4) / np.arange(2, 6) * 2,
                    phi=rng.uniform(0, 2 * np.pi, 4))
    raise ValueError(family)


def sample_shape(family, p, n, rng):
    """``n`` points of the shape with parameters ``p`` (metres)."""
    if family == "rope":
        def curve(s):
            return np.stack([0.6 * (s - 0.5),
                             p["amp"][0] * np.sin(2 * np.pi * p["k"][0] * s + p["phi"][0]),
                             0.02 + 0.03 * p["amp"][1] * np.sin(2 * np.pi * p["k"][1] * s
                                                                + p["phi"][1])], axis=1)
        centre = _sample_curve(curve, n, rng)
        off = rng.normal(size=(n, 3))
        return centre + 0.01 * off / np.linalg.norm(off, axis=1, keepdims=True)
    if family == "towel":
        u = rng.uniform([-0.25, -0.175], [0.25, 0.175], (n, 2))
        z = 0.005 * np.sin(2 * np.pi * p["k"][0] * u[:, 0] + p["phi"][0]) * np.cos(
            2 * np.pi * p["k"][1] * u[:, 1] + p["phi"][1])
        return np.column_stack([u, z])
    if family == "patch":
        u = rng.uniform(-0.2, 0.2, (n, 2))
        z = sum(h * np.exp(-np.sum((u - c) ** 2, axis=1) / (2 * w * w))
                for c, h, w in zip(p["c"], p["h"], p["w"]))
        return np.column_stack([u, z])
    if family == "contour":
        def curve(s):
            t = 2 * np.pi * s
            r = 0.2 * (1 + sum(a * np.cos(k * t + f) for a, k, f in zip(p["a"], range(2, 6),
                                                                        p["phi"])))
            return np.stack([r * np.cos(t), r * np.sin(t)], axis=1)
        return _sample_curve(curve, n, rng)
    raise ValueError(family)


def diagonal(p):
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


def _rigid_motion(x, rng):
    """The rigid part of a case's warp: box centre, rotation (about the vertical, then a tilt
    in 3-D) and translation, drawn from ``rng`` (the first draws of the seed's warp stream)."""
    d = x.shape[1]
    diag = diagonal(x)
    c = 0.5 * (x.max(axis=0) + x.min(axis=0))
    a = rng.uniform(-0.35, 0.35)
    rot = np.eye(d)
    rot[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    if d == 3:
        axis = np.array([np.cos(b := rng.uniform(0, 2 * np.pi)), np.sin(b), 0.0])
        tilt = rng.uniform(-0.1, 0.1)
        kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = (np.eye(3) + np.sin(tilt) * kx + (1 - np.cos(tilt)) * kx @ kx) @ rot
    t = rng.uniform(-0.05, 0.05, d) * diag
    return c, rot, t


class Warp:
    """The known smooth warp of a case (metres, fixed by the seed): rigid motion plus four
    Gaussian bumps (the first family, ``--warp gauss``)."""

    def __init__(self, x, seed):
        rng = np.random.default_rng(20_000 + seed)
        d = x.shape[1]
        diag = diagonal(x)
        self.c, self.rot, self.t = _rigid_motion(x, rng)
        lo, hi = x.min(axis=0), x.max(axis=0)
        self.bumps = [(rng.uniform(lo, hi), rng.normal(size=d)) for _ in range(4)]
        self.bumps = [(b, 0.06 * diag * v / np.linalg.norm(v)) for b, v in self.bumps]
        self.width = 0.25 * diag

    def nonrigid(self, p):
        """The bump displacement of points ``p`` (before the rigid motion is added)."""
        out = np.zeros_like(p, dtype=float)
        for b, v in self.bumps:
            out = out + np.exp(-np.sum((p - b) ** 2, axis=1) / (2 * self.width ** 2))[:, None] * v
        return out

    def __call__(self, p):
        out = (p - self.c) @ self.rot.T + self.c + self.t
        for b, v in self.bumps:  # the summation order of the committed results
            out = out + np.exp(-np.sum((p - b) ** 2, axis=1) / (2 * self.width ** 2))[:, None] * v
        return out


class BarrWarp:
    """The second family's warp (``--warp barr``, metres, fixed by the seed): Barr's taper,
    twist (3-D) and bend about the source's principal horizontal axis, then the first family's
    rigid motion of the same seed.  ``deform(p)``: the non-rigid map alone (``(k, d)`` points
    in the source's frame); ``__call__``: the whole warp."""

    RMS_RANGE = (0.04, 0.06)  # RMS non-rigid displacement, fraction of the source's diagonal

    def __init__(self, x, seed):
        x = np.asarray(x, float)
        self.c, self.rot, self.t = _rigid_motion(x, np.random.default_rng(20_000 + seed))
        rng = np.random.default_rng(30_000 + seed)  # the Barr draws: their own stream
        d = x.shape[1]
        h = x[:, :2] - x[:, :2].mean(axis=0)
        a2 = np.linalg.svd(h, full_matrices=False)[2][0]
        a2 = a2 if a2[np.argmax(np.abs(a2))] > 0 else -a2  # a fixed sign
        if d == 3:
            a = np.array([a2[0], a2[1], 0.0])
            side = np.array([-a2[1], a2[0], 0.0])
            psi = rng.uniform(0, 2 * np.pi)
            b = np.cos(psi) * side + np.sin(psi) * np.array([0.0, 0.0, 1.0])
            self.frame = np.stack([a, b, np.cross(a, b)])  # rows: axis, bend direction, third
        else:
            self.frame = np.stack([a2, np.array([-a2[1], a2[0]])])
        u = (x - self.c) @ self.frame.T
        self.length = float(np.ptp(u[:, 0]))
        shape = rng.choice([-1.0, 1.0], 3) * rng.uniform(0.5, 1.0, 3)  # bend, twist, taper
        if d == 2:
            shape[1] = 0.0
        self.target = rng.uniform(*self.RMS_RANGE) * diagonal(x)

        def rms(scale):
            moved = self._deform(x, scale * shape) - x
            return float(np.sqrt(np.mean(np.sum(moved ** 2, axis=1))))

        lo, hi = 0.0, 1.0
        while rms(hi) < self.target:
            hi *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if rms(mid) < self.target else (lo, mid)
        self.bend, self.twist, self.taper = 0.5 * (lo + hi) * shape
        self.rms = rms(0.5 * (lo + hi))
        r, q0 = self._factors(x)
        if not (np.max(np.abs(self.bend * u[:, 0] / self.length)) < np.pi / 2
                and r.min() > 0.5 and np.min(1.0 - self.bend / self.length * q0) > 0.5):
            raise RuntimeError(f"the Barr warp of seed {seed} is not safely invertible: bend "
                               f"{self.bend}, twist {self.twist}, taper {self.taper}")

    def _factors(self, p):
        """The taper factor ``r`` and the bend-direction coordinate ``q0`` (after taper and
        twist) at ``p``: the Jacobian determinant of ``deform`` is ``r^(d-1) (1 - k q0)``."""
        u = (np.asarray(p, float) - self.c) @ self.frame.T
        r = 1.0 + self.taper * u[:, 0] / self.length
        q = u[:, 1:] * r[:, None]
        if q.shape[1] == 2:
            ang = self.twist * u[:, 0] / self.length
            q0 = np.cos(ang) * q[:, 0] - np.sin(ang) * q[:, 1]
        else:
            q0 = q[:, 0]
        return r, q0

    def _deform(self, p, params):
        bend, twist, taper = params
        u = (np.asarray(p, float) - self.c) @ self.frame.T
        s = u[:, 0]
        q = u[:, 1:] * (1.0 + taper * s / self.length)[:, None]
        if q.shape[1] == 2:
            ang = twist * s / self.length
            cs, sn = np.cos(ang), np.sin(ang)
            q = np.column_stack([cs * q[:, 0] - sn * q[:, 1], sn * q[:, 0] + cs * q[:, 1]])
        k = bend / self.length
        th = k * s
        # the axis onto an arc of radius 1 / k (stable at k -> 0: sin(ks) / k, (1 - cos ks) / k)
        sin_k = s * np.sinc(th / np.pi)
        one_cos_k = 0.5 * k * s * s * np.sinc(th / (2 * np.pi)) ** 2
        s2 = sin_k - q[:, 0] * np.sin(th)
        q0 = one_cos_k + q[:, 0] * np.cos(th)
        u2 = np.column_stack([s2, q0, q[:, 1:]])
        return u2 @ self.frame + self.c

    def deform(self, p):
        return self._deform(p, (self.bend, self.twist, self.taper))

    def nonrigid(self, p):
        """The non-rigid displacement ``deform(p) - p`` (before the rigid motion)."""
        return self.deform(p) - np.asarray(p, float)

    def __call__(self, p):
        return (self.deform(p) - self.c) @ self.rot.T + self.c + self.t


WARPS = {"gauss": Warp, "barr": BarrWarp}


def make_case(family, n, outliers, occlusion, seed, units="m", warp="gauss"):
    """One registration problem (``warp``: ``"gauss"`` or ``"barr"``, the family of the known
    warp).  Returns a dict of float64 arrays in ``units``."""
    p = shape_params(family, seed)
    rng = np.random.default_rng(seed * 7919 + FAMILIES.index(family))
    x = sample_shape(family, p, n, rng)
    warp = WARPS[warp](x, seed)
    truth = warp(x)
    diag = diagonal(truth)
    noisy_truth = truth + rng.normal(scale=NOISE * diag, size=truth.shape)
    y = noisy_truth
    visible_x = np.ones(n, bool)
    if occlusion > 0:
        centre = truth[rng.integers(n)]
        d2 = np.sum((truth - centre) ** 2, axis=1)
        visible_x = d2 > np.sort(d2)[int(round(occlusion * n)) - 1]
        y = noisy_truth[visible_x]
    if outliers > 0:
        lo, hi = truth.min(axis=0), truth.max(axis=0)
        grow = 0.05 * (hi - lo)
        y = np.concatenate([y, rng.uniform(lo - grow, hi + grow, (int(round(outliers * len(y))),
                                                                  y.shape[1]))])
    y = y[rng.permutation(len(y))]
    scale = 1000.0 if units == "mm" else 1.0
    return dict(x=x * scale, y=y * scale, truth=truth * scale, noisy_truth=noisy_truth * scale,
                visible=visible_x, diag=diag * scale)


def rmse_pct(warped, case):
    err = np.sqrt(np.mean(np.sum((np.asarray(warped, float) - case["truth"]) ** 2, axis=1)))
    return 100.0 * err / case["diag"]


def case_grid(which, quick=False, sizes=None):
    """``(family, condition, n, seed, units)`` tuples of a set (``sizes``: a subset of n)."""
    out = []
    if which in ("tune", "tune2"):
        grid = (((120, 250), (100,)) if which == "tune" else ((120, 250, 600), (100, 101)))
        for fam, cond, n, seed in itertools.product(FAMILIES, TUNE_CONDITIONS, *grid):
            out.append((fam, cond, n, seed, "m"))
        return out[::4] if quick else out
    sizes = sizes or ((100, 500) if quick else (100, 500, 2000))
    for fam, cond, n, units in itertools.product(FAMILIES, TEST_CONDITIONS, sizes, ("m", "mm")):
        seeds = (0,) if (n == 2000 or quick) else (0, 1)
        for seed in seeds:
            out.append((fam, cond, n, seed, units))
    return out


def build(spec, warp="gauss"):
    fam, cond, n, seed, units = spec
    levels = (TUNE_CONDITIONS if seed >= 100 else TEST_CONDITIONS)[cond]
    return make_case(fam, n, levels[0], levels[1], seed, units, warp)


# ---- our methods --------------------------------------------------------------------------
def run_ours(case, method, **kw):
    import jax

    import tpsn_jax as tj

    x, y = case["x"].astype(np.float32), case["y"].astype(np.float32)
    if method == "register":
        fn = lambda: tj.register(x, y, **kw)
        warp = lambda r: r.transform(x)
    elif method == "tps_rpm_bij":
        fn = lambda: tj.tps_rpm_bij(x, y, **kw)
        warp = lambda r: r.transform(x)
    else:
        raise ValueError(method)
    t0 = time.perf_counter()
    res = fn()
    out = np.asarray(jax.block_until_ready(warp(res)))
    return out, time.perf_counter() - t0


def floor(case):
    import tpsn_jax as tj

    vis = case["visible"]
    x = case["x"][vis].astype(np.float32)
    y = case["noisy_truth"][vis].astype(np.float32)
    best = np.inf
    for bend in (1e-5, 1e-4, 1e-3, 1e-2, 0.1, 1.0):
        reg = tj.register(x, y, method="tps", bend_final=bend)
        best = min(best, rmse_pct(reg.transform(case["x"].astype(np.float32)), case))
    return best


def model_floors(case, bends=tuple(10.0 ** np.arange(-6, 1.5, 0.5)),
                 lams=tuple(10.0 ** np.arange(-4, 1.5, 0.5)), betas=(0.5, 1.0, 2.0, 4.0)):
    """Oracle fits with the known correspondences of the visible points (float64 NumPy), to
    tell the model's limit from the matching's: ``tps`` (the TPS floor on a finer bend grid,
    with the reference's ``-r`` / ``r^2 log r`` kernel and an affine part, in the unit box),
    and ``gauss`` (CPD's model: a rigid Kabsch fit plus a Gaussian-kernel displacement
    ``G W``, ``G_ij = exp(-|x_i - x_j|^2 / 2 beta^2)``, ridge ``lam``, in CPD's normalisation
    to unit RMS radius); each the best over its grid (% of the diagonal)."""
    vis = case["visible"]
    xa, ta = case["x"], case["noisy_truth"]
    x, t = xa[vis], ta[vis]
    d = x.shape[1]
    c = 0.5 * (xa.max(0) + xa.min(0))
    side = float(np.max(xa.max(0) - xa.min(0)))

    def kern(a, b):
        r = np.sqrt(np.maximum(np.sum((a[:, None] - b[None]) ** 2, axis=-1), 0.0))
        if d == 3:
            return -r
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(r > 0, r * r * np.log(r), 0.0)

    xu, tu, au = (x - c) / side, (t - c) / side, (xa - c) / side
    k = kern(xu, xu)
    p = np.column_stack([np.ones(len(xu)), xu])
    n = len(xu)
    best_tps = np.inf
    for bend in bends:
        lhs = np.block([[k + bend * np.eye(n), p], [p.T, np.zeros((d + 1, d + 1))]])
        sol = np.linalg.lstsq(lhs, np.vstack([tu, np.zeros((d + 1, d))]), rcond=None)[0]
        out = kern(au, xu) @ sol[:n] + np.column_stack([np.ones(len(au)), au]) @ sol[n:]
        best_tps = min(best_tps, rmse_pct(out * side + c, case))
    mu = t.mean(0)
    sc = np.sqrt(np.mean(np.sum((t - mu) ** 2, axis=1)))
    xn, tn, an = (x - mu) / sc, (t - mu) / sc, (xa - mu) / sc
    mx, mt = xn.mean(0), tn.mean(0)
    u, _, vt = np.linalg.svd((xn - mx).T @ (tn - mt))
    fix = np.ones(d)
    fix[-1] = np.sign(np.linalg.det(u @ vt))
    rot = (vt.T * fix) @ u.T
    rn = (xn - mx) @ rot.T + mt
    ra = (an - mx) @ rot.T + mt
    best_g = np.inf
    for beta in betas:
        g = np.exp(-np.sum((rn[:, None] - rn[None]) ** 2, axis=-1) / (2 * beta * beta))
        ga = np.exp(-np.sum((ra[:, None] - rn[None]) ** 2, axis=-1) / (2 * beta * beta))
        for lam in lams:
            w = np.linalg.solve(g + lam * np.eye(n), tn - rn)
            best_g = min(best_g, rmse_pct((ra + ga @ w) * sc + mu, case))
    return dict(tps=best_tps, gauss=best_g)


def model_floor_table(out_dir, warp="gauss", sizes=(100, 500), seeds=(0, 1), tag=""):
    """:func:`model_floors` over the families, conditions clean and hard (outliers do not
    change the visible correspondences, so they equal clean and hard), ``sizes`` and ``seeds``,
    metres, for the warp family ``warp``; writes ``model_floors[_<warp>]<tag>.json``."""
    rows = []
    for f, c, n, s in itertools.product(FAMILIES, ("clean", "hard"), sizes, seeds):
        rows.append(dict(family=f, condition=c, n=n, seed=s, warp=warp,
                         **model_floors(build((f, c, n, s, "m"), warp))))
        print(rows[-1], flush=True)
    name = "model_floors" + ("" if warp == "gauss" else f"_{warp}") + tag + ".json"
    _write_json(os.path.join(out_dir, name), dict(protocol=model_floors.__doc__, rows=rows))
    return rows


def ablation(out_dir, change, warps=("gauss", "barr"), conditions=("clean", "hard"),
             sizes=(100, 500), seeds=(0, 1), tag=""):
    """A diagnosis, not a tuning step: ``register()`` with its defaults and with ``change`` (a
    dict of Config / Params overrides) on the test clouds of ``warps`` x ``conditions`` x
    ``sizes`` x ``seeds`` (metres), both in one process; writes ``ablation<tag>.json`` with
    the errors (% of the diagonal) and prints the seed-averaged cells."""
    import jax

    import tpsn_jax as tj

    rows = []
    for w, f, c, n, s in itertools.product(warps, FAMILIES, conditions, sizes, seeds):
        case = build((f, c, n, s, "m"), w)
        x, y = case["x"].astype(np.float32), case["y"].astype(np.float32)
        row = dict(family=f, condition=c, n=n, seed=s, units="m", warp=w)
        for name, kw in (("default", {}), ("changed", change)):
            out = np.asarray(jax.block_until_ready(tj.register(x, y, **kw).transform(x)))
            row[name] = rmse_pct(out, case)
        rows.append(row)
        print(row, flush=True)
    _write_json(os.path.join(out_dir, f"ablation{tag}.json"), dict(
        change=change, doc=ablation.__doc__, rows=rows))
    return rows


# ---- CPD in another interpreter -------------------------------------------------------------
CPD_VARIANTS = ("pycpd D", "pycpd RD", "pycpd D w=0.1", "pycpd RD w=0.1", "probreg D",
                "probreg RD")
_CPD_SCRIPT = r"""
import json, sys, time, numpy as np
data = np.load(sys.argv[1])
variants = json.loads(sys.argv[2])
out = {}

def norm(p):
    c = p.mean(axis=0)
    s = np.sqrt(np.mean(np.sum((p - c) ** 2, axis=1)))
    return (p - c) / s, c, s

def pycpd_run(x, y, rigid, w):
    from pycpd import DeformableRegistration, RigidRegistration
    if rigid:
        x, _ = RigidRegistration(X=y, Y=x, w=w).register()
    ty, _ = DeformableRegistration(X=y, Y=x, w=w).register()
    return ty

def probreg_run(x, y, rigid):
    from probreg import cpd
    d = x.shape[1]
    if rigid:
        x3 = np.column_stack([x, np.zeros(len(x))]) if d == 2 else x
        y3 = np.column_stack([y, np.zeros(len(y))]) if d == 2 else y
        tf, _, _ = cpd.registration_cpd(x3, y3, tf_type_name="rigid")
        x = np.asarray(tf.transform(x3))[:, :d]
    tf, _, _ = cpd.registration_cpd(x, y, tf_type_name="nonrigid")
    return np.asarray(tf.transform(x))

for key in sorted({k.rsplit("/", 1)[0] for k in data.files}):
    x, y = data[key + "/x"], data[key + "/y"]
    xn, _, _ = norm(x)
    yn, cy, sy = norm(y)
    for v in variants:
        t0 = time.perf_counter()
        try:
            if v.startswith("pycpd"):
                ty = pycpd_run(xn, yn, " RD" in v, 0.1 if "w=0.1" in v else 0.0)
            else:
                ty = probreg_run(xn, yn, " RD" in v)
            out[key + "|" + v] = dict(warped=(ty * sy + cy).tolist(),
                                      time_s=time.perf_counter() - t0)
        except Exception as err:
            out[key + "|" + v] = dict(error=repr(err)[:300])
        print(key, v, out[key + "|" + v].get("time_s"), flush=True)
        json.dump(out, open(sys.argv[3] + ".tmp", "w"))  # a partial result survives a kill
json.dump(out, open(sys.argv[3], "w"))
"""


def run_cpd(cases, python, variants=CPD_VARIANTS):
    """``{(key, variant): (warped or None, time_s, error)}`` for ``cases = {key: case}``."""
    with tempfile.TemporaryDirectory() as tmp:
        data, script, out = (os.path.join(tmp, f) for f in ("d.npz", "cpd.py", "out.json"))
        np.savez(data, **{f"{k}/x": c["x"] for k, c in cases.items()},
                 **{f"{k}/y": c["y"] for k, c in cases.items()})
        with open(script, "w") as fh:
            fh.write(_CPD_SCRIPT)
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
                   MKL_NUM_THREADS="1")  # one thread, as the table says
        proc = subprocess.run([python, script, data, json.dumps(list(variants)), out],
                              stdout=sys.stdout, stderr=subprocess.PIPE, text=True,
                              timeout=6 * 3600, env=env)
        if proc.returncode != 0:
            raise RuntimeError(f"CPD subprocess failed: {proc.stderr[-800:]}")
        raw = json.load(open(out))
    res = {}
    for key, val in raw.items():
        k, v = key.split("|")
        res[(k, v)] = ((np.asarray(val["warped"]) if "warped" in val else None),
                       val.get("time_s"), val.get("error"))
    return res


def key_of(spec):
    return "_".join(str(s) for s in spec)


def row_key(row):
    """The key of a result row: its case, and its warp family unless the first (``gauss``:
    rows written before the second family existed carry no ``warp``)."""
    key = key_of((row["family"], row["condition"], row["n"], row["seed"], row["units"]))
    warp = row.get("warp", "gauss")
    return key if warp == "gauss" else f"{key}_{warp}"


# ---- tuning: coordinate search over the "auto" method's hyper-parameters on the tuning set -----
TUNE_GRID = (
    ("temp_spacing", (0.03, 0.1, 0.3)),
    ("bend_final", (1e-4, 1e-3, 1e-2)),
    ("outlier_prior", (0.3, 0.1, 0.01)),
    ("prior_power", (0.0, 1.5)),
    ("outlier_frac", (0.1, 1.0)),
    ("bidirectional", (True, False)),
    ("init", ("translation", "median_scale")),
    ("temp_init", (0.01, 0.03, 0.1)),
    ("bend_init", (0.03, 0.1, 0.3)),
    ("rot_coef", (1e-4, 1e-2)),
)
TUNE_START = dict(temp_spacing=0.1)  # from a first, aborted pass on larger clouds (tuning set)
# second pass (--refine): around pass 1's choice, further out where pass 1 chose an end value
TUNE_GRID_REFINE = (
    ("temp_spacing", (0.01, 0.03)),
    ("outlier_prior", (1e-4, 3e-4, 1e-3, 3e-3, 0.01)),
    ("bend_final", (3e-4, 1e-3, 3e-3)),
    ("temp_init", (3e-3, 0.01)),
    ("bidirectional", (True, False)),
    ("prior_power", (0.0, 0.5)),
    ("rot_coef", (1e-5, 1e-4, 1e-3)),
)
PASS1_CHOICE = dict(bend_init=0.1, bend_final=1e-3, temp_init=0.01, temp_spacing=0.03,
                    rot_coef=1e-4, outlier_prior=0.01, prior_power=0.0, outlier_frac=1.0,
                    bidirectional=False, init="translation")
# tuning set v2 (--tune --v2): the first tuning set (one seed, n <= 250) held no dense curve,
# and the first test run showed contours of 500 points failing with every v1 setting; v2 adds a
# seed and n = 600 and the cap on the annealing ratio, and starts from the v1 choice
TUNE_GRID_V2 = (
    ("temp_ratio", (100.0, 1e3, 1e4, 1e9)),
    ("temp_init", (0.01, 0.03, 0.1)),
    ("temp_spacing", (0.03, 0.1, 0.3)),
    ("outlier_prior", (1e-4, 1e-3, 1e-2)),
    ("bend_final", (3e-4, 1e-3)),
    ("bidirectional", (True, False)),
    ("init", ("translation", "median_scale")),
)
V1_CHOICE = dict(PASS1_CHOICE, outlier_prior=1e-4, temp_ratio=1e9)
# tuning set v2, third round (--tune --v3): the greedy v2 search cost ~8 min a setting, too slow
# to finish, so a short designed list is scored instead, each candidate a model-based change
# written down before any was scored: a hotter start (T_init = 0.1, about CPD's initial
# sigma^2 = mean squared distance / d of clouds filling the unit box), the cap on the annealing
# ratio, slower annealing (more iterations), the outlier prior of a uniform component (CPD's w:
# relative to one Gaussian match it grows like T^{d/2}, prior_power 1 to 1.5), and the
# backward term.  Choice: the lowest geometric mean; the count of cases above 1 % is reported.
V3_CANDIDATES = (
    dict(),
    dict(temp_init=0.1),
    dict(temp_ratio=1e3),
    dict(temp_init=0.1, temp_ratio=1e3),
    dict(temp_init=0.1, temp_ratio=1e3, n_iter=40),
    dict(temp_init=0.1, temp_ratio=1e4, n_iter=40),
    dict(temp_init=0.1, temp_ratio=1e3, prior_power=1.0),
    dict(temp_init=0.1, temp_ratio=1e3, n_iter=40, prior_power=1.0, outlier_prior=1e-3),
    dict(temp_init=0.1, temp_ratio=1e3, bidirectional=True),
    # added after 0-3 and 6 were scored (the hot start lost everywhere, so 4, 5, 7 and 8, built
    # on it, were stopped unscored): the other two changes on top of the best so far (2)
    dict(temp_ratio=1e3, n_iter=40),
    dict(temp_ratio=1e3, prior_power=1.0),
)


# fourth round (--tune --v4), written down before any was scored: a rigid first stage
# (Config.rigid_iter / rigid_select, Params.rigid_temp_init / rigid_temp_end), as CPD users
# run rigid then deformable CPD: the remaining tuning-set failure (contour 600, seed 101) and
# its test-set twin (contour 500, seed 1) fail with every TPS setting and only rigid + CPD
# registers them.  Base: the v3 choice (V3_CANDIDATES[9], score 0.257 in tuning_v3_9.json;
# the same code path when rigid_iter = 0).  Candidates: 20 rigid iterations from T = 0.1
# (about CPD's initial sigma^2 in the unit box) to the TPS stage's first temperature
# (rigid_temp_end = 1), or one decade below it (0.1).  Rule: the lowest geometric mean; a rigid stage is adopted only if it beats
# the base.
V3_CHOICE = dict(V1_CHOICE, **V3_CANDIDATES[9])
V4_CANDIDATES = (
    dict(rigid_iter=20, rigid_temp_init=0.1, rigid_temp_end=1.0, rigid_select=False),
    dict(rigid_iter=20, rigid_temp_init=0.1, rigid_temp_end=0.1, rigid_select=False),
    # added after candidate 0 was scored (0.297 vs 0.257: it fixed the dense contours, 2.37 ->
    # 0.23 %, and broke occluded ones, 0.1-0.26 -> 1-4 %) and before candidate 1's score was
    # seen: both starts annealed, the one whose target log-likelihood under the warped source's
    # mixture is higher at the last temperature kept (a model-based choice, twice the cost)
    dict(rigid_iter=20, rigid_temp_init=0.1, rigid_temp_end=1.0, rigid_select=True),
)
RIGID_KEYS = ("rigid_iter", "rigid_temp_init", "rigid_temp_end", "rigid_select")
# fifth round (--tune --v5 --warp gauss|barr, then --v5-combine), written down before any was
# scored.  Why: the second warp family (Barr's bend, twist, taper) showed the defaults, chosen
# on Gaussian-bump warps only, too stiff at the end (a test-set diagnosis: bend_final 1e-4
# gave 0.48x the error on Barr cells and hurt 15 of 16 bump cells), so the tuning set itself
# must hold both families.  Tuning set v3: tuning set v2 (case_grid("tune2"), seeds 100-101,
# disjoint from the test set) under both warps, 96 + 96 clouds, equal weight (tune_specs: the
# 16 Barr cases whose warp is not safely invertible take seed 102).  Objective: the
# one of _tune_round (geometric mean RMSE, % of the diagonal, over all source points) on the
# union, with each family's geometric mean and the count above 1 % reported too.  Base:
# register()'s defaults (V5_BASE: the v4 choice).  Candidates, changes to the final bend only
# (the one change the diagnosis pointed at): the current 1e-3, 3e-4, 1e-4 (unit box), and one
# model-based rule, "bend_tied": the final bend follows the final temperature as in
# Chui-Rangarajan's TPS-RPM, where the regularisation is annealed in proportion to the
# temperature (lambda ~ T): bend_final = bend_init * T_final / T_init, with T_final the
# density-tied last temperature of "auto" (temp_spacing * h^2, capped at temp_ratio below
# T_init), so a finely sampled cloud, whose last correspondences resolve finer detail, gets a
# softer final spline (range bend_init / temp_ratio = 1e-4 to bend_init).  Disclosure: this
# rule was formed after the test-set diagnosis had shown 1e-4 hurting sparse (n = 100) bump
# clouds and helping denser Barr clouds.  Rule: the lowest union geometric mean; the lead
# decides whether to adopt it (this round changes no default).
V5_WARPS = ("gauss", "barr")
V5_BASE = dict(V3_CHOICE, **V4_CANDIDATES[2])
V5_CANDIDATES = (
    dict(),
    dict(bend_final=3e-4),
    dict(bend_final=1e-4),
    dict(bend_tied=True),
)

# sixth round (--tune --v6 --warp gauss|barr, then --v6-combine), written down before any
# candidate was scored.  Why: Chui-Rangarajan's TPS-RPM anneals the temperature by a rate of
# 0.93 per iteration; "auto" anneals its capped ratio (temp_ratio = 1e3) over n_iter = 40
# iterations, a rate of 1e3^(-1/40) = 0.84, so dense clouds, whose density-tied last
# temperature reaches the cap, cool twice as fast as TPS-RPM's published schedule.
# Disclosure: the round was prompted by a test-set diagnosis of one cloud (contour clean 500
# seed 1: 4.16 % with 40 iterations, 0.064 % with 80) and by round v5's Barr ablation
# (n_iter = 80: 0.96x on 16 Barr test cells), so it is not blind to the direction of the
# change.  Tuning set v3 (both warp families, 96 + 96 clouds, as round v5), objective as round
# v5 (geometric mean RMSE on the union; per family and counts above 1 % reported).  Base:
# register()'s adopted defaults (V6_BASE = round v5's candidate 1).  Candidates (the number
# of annealing iterations only; the rigid stage keeps its 20): 0 the current 40; 1 60 (rate
# 0.89); 2 95 (rate 0.93 at the cap: ln(1e3) / -ln(0.93) = 95, TPS-RPM's rate).  Rule: the
# lowest union score is adopted if it is at least 2 % below candidate 0's (the threshold of a
# "better" cell in the checks above); its warm time is reported beside it (the anneal's cost
# grows linearly with n_iter), then a test-set check as in round v5.
V6_BASE = dict(V5_BASE, **V5_CANDIDATES[1])
V6_CANDIDATES = (
    dict(),
    dict(n_iter=60),
    dict(n_iter=95),
)


def run_auto(x, y, mx=None, my=None, **setting):
    """``register()``'s default method (``"auto"``) with ``setting`` as its overrides (Config
    and Params fields: the rigid stage's ``RIGID_KEYS`` among them), on the clouds as given
    (``pad=False``: already padded, or exact sizes)."""
    import tpsn_jax as tj

    setting = dict(setting)
    if setting.pop("bidirectional", False):
        return _auto_bidirectional(x, y, mx, my, **setting)
    return tj.register(tj.Cloud.create(x, mask=mx), tj.Cloud.create(y, mask=my), pad=False,
                       **setting)


def _auto_bidirectional(x, y, mx, my, **setting):
    """The ``"auto"`` method with its backward fit as well (``bidirectional=True``: a tuning
    candidate only; ``register`` runs "auto" one-sided, so this calls its traceable core)."""
    import jax.numpy as jnp

    import tpsn_jax as tj
    from tpsn_jax._src import anneal

    fields = set(tj.Config.__dataclass_fields__)
    config = tj.Config().replace(**{k: v for k, v in setting.items() if k in fields})
    p = tj.Params.default("auto", x.shape[1], x.dtype).replace(
        **{k: v for k, v in setting.items() if k not in fields})
    hp = anneal.AutoParams(p.bend_init, p.bend_final, p.temp_init, p.temp_spacing, p.rot_coef,
                           p.outlier_prior, p.prior_power, p.outlier_frac, p.temp_ratio,
                           p.rigid_temp_init, p.rigid_temp_end)
    mx, my = (jnp.ones(len(a), bool) if m is None else jnp.asarray(m)
              for a, m in ((x, mx), (y, my)))
    rigid_iter, rigid_select = config.rigid_stage
    res = _auto_bidirectional_jit()(
        jnp.asarray(x), jnp.asarray(y), mx, my, hp, init=config.initial_map,
        rigid_iter=rigid_iter, rigid_select=rigid_select, n_iter=config.iterations,
        em_iter=config.em_iter, sinkhorn_iters=config.sinkhorn_iters)
    return tj.Registration(warp=res.f, inverse=res.g, correspondence=res.corr,
                           normal_correspondence=None, cost=res.cost, trace=res.trace,
                           source_mask=mx, method="auto", normalized=True)


@functools.lru_cache(maxsize=None)
def _auto_bidirectional_jit():
    import jax

    from tpsn_jax._src import anneal

    return jax.jit(functools.partial(anneal.tps_rpm_auto_core, bidirectional=True),
                   static_argnames=("init", "rigid_iter", "rigid_select", "n_iter", "em_iter",
                                    "sinkhorn_iters"))


def _tune_round(out_dir, quick, only, candidates, base, stem, choose, warp="gauss"):
    """Scores ``candidates`` (changes to ``base``) on tuning set v2 under the warp family
    ``warp``; logs to ``<stem>.json`` (``only``: a subset of their indices,
    ``<stem>_<i>.json``); with ``choose`` the log also names the best setting, which is
    returned."""
    specs = tune_specs(warp, quick)
    cases = [(c, _padded(c)) for c in (build(s, warp) for s in specs)]
    log = []
    name = f"{stem}.json" if only is None else f"{stem}_{'_'.join(map(str, only))}.json"
    best = None
    for i, change in enumerate(candidates):
        if only is not None and i not in only:
            continue
        setting = dict(base, **change)
        t0 = time.perf_counter()
        score, errs = score_setting(cases, setting)
        bad = [key_of(s) for s, e in zip(specs, errs) if e > 1.0]
        log.append(dict(index=i, change=change, setting=setting, score=score, above_1pct=len(bad),
                        worst=float(max(errs)), bad=bad, errors=errs))
        print(f"[{i}] {change}: {score:.3f}, {len(bad)} above 1 %, worst {max(errs):.2f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        record = dict(cases=[key_of(s) for s in specs], base=base, indices=only, warp=warp)
        if choose:
            best = min(log, key=lambda r: r["score"])
            record.update(chosen=best["setting"], score=best["score"])
        _write_json(os.path.join(out_dir, name), dict(record, log=log))
    return None if best is None else best["setting"]


def tune_v4(out_dir, quick=False, only=None):
    """Scores ``V4_CANDIDATES`` (changes to ``V3_CHOICE``) on tuning set v2 (``tuning_v4*.json``)."""
    _tune_round(out_dir, quick, only, V4_CANDIDATES, V3_CHOICE, "tuning_v4", choose=False)


def tune_v3(out_dir, quick=False, only=None):
    """Scores ``V3_CANDIDATES`` (changes to ``V1_CHOICE``) on tuning set v2 (``tuning_v3.json``;
    ``only``: a subset of their indices, ``tuning_v3_<i>.json``)."""
    return _tune_round(out_dir, quick, only, V3_CANDIDATES, V1_CHOICE, "tuning_v3", choose=True)


def tune_specs(warp="gauss", quick=False):
    """Tuning set v2's cases (``case_grid("tune2")``) for the warp family ``warp``.  A case
    whose Barr warp is not safely invertible (:class:`BarrWarp` raises: 16 of the 96, rope
    seed 100 at every n and patch 600 seed 100) takes the first seed from 102 up whose warp
    is, in all four conditions of its (family, n) cell alike (a tuning seed: disjoint from the
    test set), so both halves of tuning set v3 hold 96 clouds of the same cells."""
    out = []
    for spec in case_grid("tune2", quick):
        fam, cond, n, seed, units = spec
        if warp != "gauss":
            for s in itertools.chain((seed,), itertools.count(102)):
                try:
                    WARPS[warp](sample_shape(fam, shape_params(fam, s), n, np.random.default_rng(
                        s * 7919 + FAMILIES.index(fam))), s)
                except RuntimeError:
                    continue
                seed = s
                break
        out.append((fam, cond, n, seed, units))
    return out


def _round(round_):
    """``(candidates, base)`` of tuning round v5 or v6 (both on tuning set v3)."""
    return (V5_CANDIDATES, V5_BASE) if round_ == 5 else (V6_CANDIDATES, V6_BASE)


def tune_v5(out_dir, warp, quick=False, only=None, round_=5):
    """Scores round v5's (or v6's: ``round_``) candidates (changes to its base) on tuning set
    v2 under ``warp``, one half of tuning set v3 (``tuning_v<round_>_<warp>[_<i>].json``;
    :func:`combine_v5` joins them)."""
    candidates, base = _round(round_)
    _tune_round(out_dir, quick, only, candidates, base, f"tuning_v{round_}_{warp}",
                choose=False, warp=warp)


def _gmean(errs):
    return float(np.exp(np.mean(np.log(np.asarray(errs, float)))))


def combine_v5(out_dir, paths=None, round_=5):
    """Joins the per-warp logs of round v5 (or v6: ``round_``; ``paths``: default every
    ``tuning_v<round_>_<warp>*.json`` in ``out_dir``) into ``tuning_v<round_>.json``: per
    candidate scored on both halves, the union's geometric mean (equal weight: 96 clouds
    each), each family's, and the counts above 1 %; ``chosen`` the lowest union score.
    Returns the rows."""
    import glob

    candidates, base = _round(round_)
    paths = paths or sorted(p for w in V5_WARPS for p in glob.glob(
        os.path.join(out_dir, f"tuning_v{round_}_{w}*.json")))
    got = {}
    for path in paths:
        rec = json.load(open(path))
        for r in rec["log"]:
            got.setdefault(r["index"], {})[rec["warp"]] = (r, os.path.basename(path))
    rows = []
    for i in sorted(got):
        halves = got[i]
        row = dict(index=i, change=candidates[i], sources={w: h[1] for w, h in halves.items()})
        for w, (r, _) in halves.items():
            row[w] = dict(score=r["score"], above_1pct=r["above_1pct"], worst=r["worst"],
                          bad=r["bad"])
        if all(w in halves for w in V5_WARPS):
            errs = [e for w in V5_WARPS for e in halves[w][0]["errors"]]
            row.update(score=_gmean(errs), above_1pct=sum(e > 1.0 for e in errs),
                       worst=float(max(errs)))
        rows.append(row)
        print(f"[{i}] {row['change']}: union {row.get('score', float('nan')):.3f} "
              + ", ".join(f"{w} {row[w]['score']:.3f} ({row[w]['above_1pct']} > 1 %)"
                          for w in V5_WARPS if w in row), flush=True)
    full = [r for r in rows if "score" in r]
    out = dict(doc=combine_v5.__doc__, base=base, warps=V5_WARPS, rows=rows)
    if full:
        best = min(full, key=lambda r: r["score"])
        out.update(chosen=best["change"], score=best["score"])
    _write_json(os.path.join(out_dir, f"tuning_v{round_}.json"), out)
    return rows


def tied_bend_final(x, y, mx, my, setting):
    """``bend_init * T_final / T_init`` of ``"auto"`` on these clouds (candidate ``bend_tied``
    of ``V5_CANDIDATES``): the temperatures of :func:`tpsn_jax._src.anneal.auto_schedule` in the
    union's unit box, from ``setting``'s ``bend_init``, ``temp_init``, ``temp_spacing`` and
    ``temp_ratio``; a float (unit-box units)."""
    import jax.numpy as jnp

    from tpsn_jax._src import anneal

    mx, my = (jnp.ones(len(a), bool) if m is None else jnp.asarray(m)
              for a, m in ((x, mx), (y, my)))
    x, y = jnp.asarray(x), jnp.asarray(y)
    c, s = anneal.unit_box(x, y, mx, my)
    xu, yu = (x - c[None, :]) / s, (y - c[None, :]) / s
    h = jnp.maximum(anneal.median_spacing(xu, mx), anneal.median_spacing(yu, my))
    t_final = max(setting["temp_spacing"] * float(h) ** 2,
                  setting["temp_init"] / setting["temp_ratio"], 1e-12)
    t_init = max(setting["temp_init"], t_final)
    return float(setting["bend_init"] * t_final / t_init)


def _padded(case):
    from tpsn_jax import clouds

    x, y = case["x"].astype(np.float32), case["y"].astype(np.float32)
    px = clouds.pad_clouds([x], size=clouds.bucket_size(len(x)))
    py = clouds.pad_clouds([y], size=clouds.bucket_size(len(y)))
    return px.points[0], py.points[0], px.mask[0], py.mask[0]


def score_setting(cases, setting):
    """Geometric mean RMSE (% of the diagonal) of ``run_auto(**setting)`` and per-case values."""
    import jax

    errs = []
    t0 = time.perf_counter()
    for i, (case, (x, y, mx, my)) in enumerate(cases):
        if i and i % 16 == 0:
            print(f"  {i}/{len(cases)} clouds, {time.perf_counter() - t0:.0f} s", flush=True)
        kw = dict(setting)
        if kw.pop("bend_tied", False):
            kw["bend_final"] = tied_bend_final(x, y, mx, my, kw)
        res = run_auto(x, y, mx, my, **kw)
        errs.append(rmse_pct(np.asarray(jax.block_until_ready(res.transform(x)))[mx], case))
    errs = np.asarray(errs)
    return float(np.exp(np.mean(np.log(errs)))), errs.tolist()


def auto_defaults():
    """The ``"auto"`` method's defaults of the tuned names (``tj.Config()`` and
    ``tj.Params.default("auto")``; it is one-sided)."""
    import tpsn_jax as tj

    config, params = tj.Config(), tj.Params.default("auto", 3)
    # the shortest decimal of each float32 value (0.1, not 0.10000000149), as the grids write it
    value = lambda a: float(str(np.float32(a)))  # noqa: E731
    names = ("bend_init", "bend_final", "temp_init", "temp_spacing", "temp_ratio",
             "outlier_prior", "prior_power", "outlier_frac")
    out = {k: value(getattr(params, k)) for k in names}
    out.update(rot_coef=value(params.rot_coef[0]), bidirectional=False, init=config.initial_map)
    return out


def tune(out_dir, passes=1, quick=False, refine=False, v2=False):
    """Greedy coordinate search (each factor in ``TUNE_GRID`` order, ``passes`` sweeps).

    Pass 1 starts from ``TUNE_START`` over ``TUNE_GRID`` (``tuning_pass1.json``); ``refine``
    starts from its choice over ``TUNE_GRID_REFINE`` (``tuning.json``).
    """
    specs = case_grid("tune2" if v2 else "tune", quick)
    cases = [(c, _padded(c)) for c in (build(s) for s in specs)]
    setting = auto_defaults()
    setting.update(TUNE_START)
    grid = TUNE_GRID
    if refine:
        setting, grid = dict(PASS1_CHOICE), TUNE_GRID_REFINE
    if v2:
        setting, grid = dict(V1_CHOICE), TUNE_GRID_V2
    log = []
    best, errs = score_setting(cases, setting)
    log.append(dict(setting=dict(setting), score=best, errors=errs))
    print(f"start {best:.3f} {setting}", flush=True)
    for p in range(passes):
        for name, values in grid:
            for v in values:
                if v == setting[name]:
                    continue
                trial = dict(setting, **{name: v})
                t0 = time.perf_counter()
                score, errs = score_setting(cases, trial)
                log.append(dict(setting=trial, score=score, errors=errs))
                print(f"pass {p} {name}={v}: {score:.3f} (best {best:.3f}) "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)
                if score < best:
                    best, setting = score, trial
            _write_json(os.path.join(out_dir, "tuning_v2.json" if v2 else "tuning.json"), dict(
                cases=[key_of(s) for s in specs], grid=[list(g) for g in grid],
                chosen=setting, score=best, log=log))
    print(f"chosen {best:.3f} {setting}", flush=True)
    return setting


def _write_json(path, obj):
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, default=float)
    os.replace(tmp, path)


# ---- the test set --------------------------------------------------------------------------
def evaluate(args):
    import jax

    sizes = tuple(int(v) for v in args.sizes.split(",")) if args.sizes else None
    specs = case_grid("test", args.quick, sizes)
    rows = {}
    cases = {}
    from tpsn_jax import clouds

    warm = set()
    partial = os.path.join(args.out, "accuracy_partial" + (
        "" if args.warp == "gauss" else f"_{args.warp}") + f"{args.tag}.json")
    reuse = {}
    for path in (args.reuse_from.split(",") if args.reuse_from else ()):
        for old in json.load(open(path))["rows"]:
            reuse[row_key(old)] = old
    t_start = time.perf_counter()
    for i, spec in enumerate(specs):
        fam, cond, n, seed, units = spec
        case = build(spec, args.warp)
        row = dict(family=fam, condition=cond, n=n, m=len(case["y"]), seed=seed, units=units,
                   warp=args.warp)
        if args.conditions and cond not in args.conditions.split(","):
            continue
        if args.families and fam not in args.families.split(","):
            continue
        if args.units and units != args.units:
            continue
        if args.cpd_only:
            if units == "m":
                cases[row_key(row)] = case
                rows[row_key(row)] = row
            continue
        kw = {}
        if args.v6_candidate is not None:  # a round-v6 candidate (changes to V6_BASE)
            kw = dict(dict(bend_final=V6_BASE["bend_final"], n_iter=V6_BASE["n_iter"]),
                      **V6_CANDIDATES[args.v6_candidate])
        if args.v5_candidate is not None:  # a tuning candidate instead of the defaults
            # relative to V5_BASE (the defaults the round started from), not today's defaults
            kw = dict(dict(bend_final=V5_BASE["bend_final"]), **V5_CANDIDATES[args.v5_candidate])
            if kw.pop("bend_tied", False):
                kw["bend_final"] = tied_bend_final(case["x"].astype(np.float32),
                                                   case["y"].astype(np.float32), None, None,
                                                   V5_BASE)
        bucket = tuple(clouds.bucket_size(len(case[k])) for k in ("x", "y"))
        if bucket not in warm:  # the first call of a bucket compiles; time a warm one
            run_ours(case, "register", **kw)
            warm.add(bucket)
        warped, t = run_ours(case, "register", **kw)
        row["register"] = rmse_pct(warped, case)
        row["register_s"] = t
        if units == "m":
            old = reuse.get(row_key(row), {})
            if "floor" in old and "lfd" in old:  # neither depends on register()'s defaults
                row["floor"], row["lfd"] = old["floor"], old["lfd"]
            else:
                row["floor"] = floor(case)
                warped, t = run_ours(case, "tps_rpm_bij")
                row["lfd"] = rmse_pct(warped, case)
            cases[row_key(row)] = case
        rows[row_key(row)] = row
        _write_json(partial, dict(rows=list(rows.values())))
        print(f"[{i + 1}/{len(specs)} {time.perf_counter() - t_start:.0f} s] {key_of(spec)}: "
              f"register {row['register']:.3f} % ({row['register_s']:.2f} s)"
              + (f", lfd {row['lfd']:.3f} %, floor {row['floor']:.3f} %" if units == "m" else ""),
              flush=True)
    if args.cpd_from:  # CPD does not depend on this package: reuse an earlier run's results
        for path in args.cpd_from.split(","):
            for old in json.load(open(path))["rows"]:
                k = row_key(old)
                if k in rows and "cpd" in old:
                    rows[k]["cpd"] = old["cpd"]
    elif args.cpd_python:
        big = {k: c for k, c in cases.items() if rows[k]["n"] >= 2000}
        small = {k: c for k, c in cases.items() if rows[k]["n"] < 2000}
        print(f"CPD on {len(small)} + {len(big)} clouds ...", flush=True)
        res = run_cpd(small, args.cpd_python)
        if big:
            res.update(run_cpd(big, args.cpd_python, variants=(
                args.cpd_variants.split(",") if args.cpd_variants else CPD_VARIANTS_LARGE)))
        for (k, v), (warped, t, err) in res.items():
            rows[k].setdefault("cpd", {})[v] = (dict(error=err) if warped is None else
                                                dict(rmse=rmse_pct(warped, cases[k]), time_s=t))
    out = dict(machine=args.machine, jax=jax.__version__, protocol=__doc__, rows=list(rows.values()))
    if args.v5_candidate is not None:
        out["register_change"] = V5_CANDIDATES[args.v5_candidate]
    if args.v6_candidate is not None:
        out["register_change"] = V6_CANDIDATES[args.v6_candidate]
    tag = ("" if args.warp == "gauss" else f"_{args.warp}") + (
        "" if not args.sizes else "_n" + "_".join(str(v) for v in sizes)) + (
        "_cpd" if args.cpd_only else "") + args.tag
    _write_json(os.path.join(args.out, f"accuracy{tag}.json"), out)
    if os.path.exists(partial):  # the checkpoint of a cut-off run, superseded by the result
        os.remove(partial)
    if args.cpd_only:
        return 0
    table = markdown(list(rows.values()))
    with open(os.path.join(args.out, f"accuracy{tag}.md.tmp"), "w") as fh:
        fh.write(table)
    os.replace(os.path.join(args.out, f"accuracy{tag}.md.tmp"),
               os.path.join(args.out, f"accuracy{tag}.md"))
    print(table)
    return 0


CPD_VARIANTS_LARGE = ("pycpd D", "pycpd RD w=0.1", "probreg D", "probreg RD")


def _best_cpd(row):
    got = {v: r["rmse"] for v, r in row.get("cpd", {}).items() if "rmse" in r}
    if not got:
        return None, None, None
    v = min(got, key=got.get)
    return v, got[v], row["cpd"][v]["time_s"]


def markdown(rows):
    """Per (family, condition, n): seed-averaged errors (% of the diagonal) and times."""
    groups = {}
    for r in rows:
        groups.setdefault((r["family"], r["condition"], r["n"]), []).append(r)
    warps = sorted({r.get("warp", "gauss") for r in rows})
    lines = ([f"Warp family: {', '.join(warps)}", ""] if warps != ["gauss"] else []) + [
             "| family | condition | n | floor | register() | register() mm | lfd tps_rpm_bij "
             "| best CPD | CPD variant | register / CPD | register s | CPD s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    wins = {"hard": [0, 0], "all": [0, 0]}
    for (fam, cond, n), rs in groups.items():
        m_rows = [r for r in rs if r["units"] == "m"]
        mm_rows = [r for r in rs if r["units"] == "mm"]
        mean = lambda key, rr: float(np.mean([r[key] for r in rr])) if rr else float("nan")
        best = [_best_cpd(r) for r in m_rows]
        cpd = [b[1] for b in best if b[1] is not None]
        # the best CPD variant of the group: the lowest seed-averaged error
        variants = {}
        for r in m_rows:
            for v, res in r.get("cpd", {}).items():
                if "rmse" in res:
                    variants.setdefault(v, []).append((res["rmse"], res["time_s"]))
        full = {v: x for v, x in variants.items() if len(x) == len(m_rows)}
        if full:
            bv = min(full, key=lambda v: np.mean([e for e, _ in full[v]]))
            be = float(np.mean([e for e, _ in full[bv]]))
            bt = float(np.mean([t for _, t in full[bv]]))
        else:
            bv, be, bt = "-", float("nan"), float("nan")
        ours = mean("register", m_rows)
        ratio = ours / be if np.isfinite(be) else float("nan")
        if np.isfinite(ratio):
            for key in ("all",) + (("hard",) if cond == "hard" else ()):
                wins[key][0] += ratio <= 1.0
                wins[key][1] += 1
        lines.append(f"| {fam} | {cond} | {n} | {mean('floor', m_rows):.3f} | {ours:.3f} | "
                     f"{mean('register', mm_rows):.3f} | {mean('lfd', m_rows):.3f} | {be:.3f} | "
                     f"{bv} | {ratio:.2f} | {mean('register_s', m_rows):.2f} | {bt:.2f} |")
        del cpd
    lines.append("")
    lines.append(f"register() within 1.0x of the best CPD variant: hard {wins['hard'][0]} of "
                 f"{wins['hard'][1]} (family, n) cells, all conditions {wins['all'][0]} of "
                 f"{wins['all'][1]}.")
    return "\n".join(lines) + "\n"


# ---- size buckets: compiles and the cost of padding ------------------------------------------
def buckets(out_dir, count=20, source_n=300, seed=9, timed_every=3, pairs=5, rule="default",
            tag=""):
    """20 targets of sizes drawn from 50-1,000 against one source: XLA compiles per call
    (``jax.monitoring``), and on every ``timed_every``-th size the warm bucketed vs warm
    exact-size (``pad=False``) wall and process CPU time (best of ``pairs`` alternating pairs;
    the CPU time is the fairer measure on a shared machine).  A first call on a
    20-point target (bucket 24, outside the stream) takes the one-off compiles of the process
    (eager checks' scalar conversions), so the counts are those of the buckets.

    ``rule="coarse"`` passes the explicit list of :func:`tpsn_jax.clouds.bucket_size`'s
    buckets, so the source is padded like the target (the rule before the source got its
    finer buckets): the same-session baseline."""
    import jax

    import tpsn_jax as tj
    from tpsn_jax import clouds

    compiles = [0]
    jax.monitoring.register_event_duration_secs_listener(
        lambda ev, d, **kw: compiles.__setitem__(0, compiles[0] + (
            ev == "/jax/core/compile/backend_compile_duration")))
    rng = np.random.default_rng(seed)
    sizes = rng.integers(50, 1001, count)
    x = sample_shape("patch", shape_params("patch", seed), source_n, rng).astype(np.float32)
    warp = Warp(x, seed)

    def target(m):
        return warp(sample_shape("patch", shape_params("patch", seed), int(m), rng)).astype(
            np.float32)

    from tpsn_jax._src import clouds as _src_clouds

    coarse = sorted({clouds.bucket_size(k) for k in range(1, 4097)})
    extra = dict(buckets=coarse) if rule == "coarse" else {}

    cpu = []

    def timed(y, **kw):
        kw = dict(extra, **kw) if kw.get("pad", True) else kw
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(tj.register(x, y, **kw).warp.w_nd)
        cpu.append(time.process_time() - c0)  # CPU time of the process: robust to a shared CPU
        return time.perf_counter() - t0

    c0 = compiles[0]
    timed(target(20))
    warmup = dict(compiles=compiles[0] - c0)
    rows = []
    for i, m in enumerate(sizes):
        y = target(m)
        c0 = compiles[0]
        first = timed(y)
        row = dict(m=int(m), bucket=clouds.bucket_size(int(m)), compiles=compiles[0] - c0,
                   first_s=first)
        if i % timed_every == 0:
            timed(y, pad=False)  # compiles the exact size
            warm, exact, warm_cpu, exact_cpu = [], [], [], []
            for _ in range(pairs):
                warm.append(timed(y))
                warm_cpu.append(cpu[-1])
                exact.append(timed(y, pad=False))
                exact_cpu.append(cpu[-1])
            row.update(warm_s=min(warm), exact_s=min(exact), ratio=min(warm) / min(exact),
                       warm_cpu_s=min(warm_cpu), exact_cpu_s=min(exact_cpu),
                       ratio_cpu=min(warm_cpu) / min(exact_cpu))
        rows.append(row)
        print(row, flush=True)
    ratios = np.array([r["ratio"] for r in rows if "ratio" in r])
    ratios_cpu = np.array([r["ratio_cpu"] for r in rows if "ratio_cpu" in r])
    per_bucket = {}
    for r in rows:
        per_bucket[r["bucket"]] = per_bucket.get(r["bucket"], 0) + r["compiles"]
    src = (clouds.bucket_size(source_n) if rule == "coarse" else
           _src_clouds.source_bucket_size(source_n))
    summary = dict(rule=rule, source_n=source_n, source_bucket=src, calls=count, buckets=len(per_bucket),
                   compiles=int(sum(r["compiles"] for r in rows)), warmup=warmup,
                   max_compiles_per_bucket=int(max(per_bucket.values())),
                   compiles_per_bucket={int(k): int(v) for k, v in sorted(per_bucket.items())},
                   timed=len(ratios), ratio_median=float(np.median(ratios)),
                   ratio_max=float(ratios.max()), ratio_min=float(ratios.min()),
                   ratio_cpu_median=float(np.median(ratios_cpu)),
                   ratio_cpu_max=float(ratios_cpu.max()), ratio_cpu_min=float(ratios_cpu.min()),
                   load_avg=os.getloadavg())
    print(summary)
    _write_json(os.path.join(out_dir, f"buckets{tag}.json"), dict(summary=summary, rows=rows))
    return summary


def bucket_timing(out_dir, sizes=(322, 450, 684, 808, 931), source_n=300, seed=9, repeats=5,
                  tag=""):
    """Warm time of one target size under three rules in one process, interleaved: the default
    padding (finer source buckets), the coarse rule (source padded like the target) and the
    exact size (``pad=False``); best of ``repeats`` rounds, wall and process CPU time."""
    import jax

    import tpsn_jax as tj
    from tpsn_jax import clouds

    coarse = sorted({clouds.bucket_size(k) for k in range(1, 4097)})
    rules = {"default": {}, "coarse": dict(buckets=coarse), "exact": dict(pad=False)}
    rng = np.random.default_rng(seed)
    x = sample_shape("patch", shape_params("patch", seed), source_n, rng).astype(np.float32)
    warp = Warp(x, seed)
    rows = []
    for m in sizes:
        y = warp(sample_shape("patch", shape_params("patch", seed), int(m), rng)).astype(
            np.float32)
        best = {k: [np.inf, np.inf] for k in rules}
        for kw in rules.values():
            jax.block_until_ready(tj.register(x, y, **kw).warp.w_nd)  # compile
        for _ in range(repeats):
            for name, kw in rules.items():
                t0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(tj.register(x, y, **kw).warp.w_nd)
                best[name] = [min(best[name][0], time.perf_counter() - t0),
                              min(best[name][1], time.process_time() - c0)]
        row = dict(m=int(m), bucket=clouds.bucket_size(int(m)), load_avg=os.getloadavg(),
                   **{f"{k}_s": v[0] for k, v in best.items()},
                   **{f"{k}_cpu_s": v[1] for k, v in best.items()})
        for k in ("default", "coarse"):
            row[f"{k}_ratio"] = best[k][0] / best["exact"][0]
            row[f"{k}_ratio_cpu"] = best[k][1] / best["exact"][1]
        rows.append(row)
        print(row, flush=True)
    summary = {f"{k}_{q}_median": float(np.median([r[f"{k}_{q}"] for r in rows]))
               for k in ("default", "coarse") for q in ("ratio", "ratio_cpu")}
    summary.update({f"{k}_ratio_max": float(max(r[f"{k}_ratio"] for r in rows))
                    for k in ("default", "coarse")})
    print(summary)
    _write_json(os.path.join(out_dir, f"bucket_timing{tag}.json"), dict(
        source_n=source_n, repeats=repeats, summary=summary, rows=rows))
    return summary


def default_cost(out_dir, n=500, repeats=3, tag=""):
    """Warm time of ``register()``'s default (rigid stage + choice) against the v3 defaults
    (one annealing) on the hard test clouds of size ``n``, seed 0, interleaved (best of
    ``repeats``, wall and process CPU time)."""
    import jax

    rows = []
    for fam in FAMILIES:
        case = build((fam, "hard", n, 0, "m"))
        x, y = case["x"].astype(np.float32), case["y"].astype(np.float32)
        runs = {"default": {}, "v3": dict(rigid_iter=0, rigid_select=False)}
        best = {k: [np.inf, np.inf] for k in runs}
        for kw in runs.values():
            jax.block_until_ready(run_auto(x, y, **kw).warp.w_nd)  # compile
        for _ in range(repeats):
            for name, kw in runs.items():
                t0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(run_auto(x, y, **kw).warp.w_nd)
                best[name] = [min(best[name][0], time.perf_counter() - t0),
                              min(best[name][1], time.process_time() - c0)]
        row = dict(family=fam, n=n, m=len(y), load_avg=os.getloadavg(),
                   **{f"{k}_s": v[0] for k, v in best.items()},
                   **{f"{k}_cpu_s": v[1] for k, v in best.items()},
                   ratio=best["default"][0] / best["v3"][0],
                   ratio_cpu=best["default"][1] / best["v3"][1])
        rows.append(row)
        print(row, flush=True)
    _write_json(os.path.join(out_dir, f"default_cost{tag}.json"), dict(rows=rows))


def merge_tables(paths, out_path):
    """Merges the rows of accuracy JSON files (a later file adds the keys an earlier one lacks:
    e.g. a register() run and a CPD-only run of the same cases) and writes the JSON and table."""
    rows, meta = {}, {}
    for path in paths:
        data = json.load(open(path))
        meta.update({k: v for k, v in data.items() if k != "rows"})
        for r in data["rows"]:
            key = row_key(r)
            if key in rows:
                for k, v in r.items():
                    rows[key].setdefault(k, v)
            else:
                rows[key] = dict(r)
    rows = [r for r in rows.values() if "register" in r]
    _write_json(out_path + ".json", dict(meta, sources=[os.path.basename(p) for p in paths],
                                         rows=rows))
    table = markdown(rows)
    with open(out_path + ".md.tmp", "w") as fh:
        fh.write(table)
    os.replace(out_path + ".md.tmp", out_path + ".md")
    print(table)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", choices=("test", "tune"), default="test")
    parser.add_argument("--tune", action="store_true", help="run the tuning sweep (tuning set)")
    parser.add_argument("--passes", type=int, default=1)
    parser.add_argument("--refine", action="store_true", help="the second tuning pass")
    parser.add_argument("--v2", action="store_true", help="tuning set v2 (see TUNE_GRID_V2)")
    parser.add_argument("--v3", action="store_true",
                        help="score V3_CANDIDATES on tuning set v2 (with --tune)")
    parser.add_argument("--v4", action="store_true",
                        help="score V4_CANDIDATES (the rigid first stage) on tuning set v2")
    parser.add_argument("--v5", action="store_true",
                        help="score V5_CANDIDATES (the final bend) on tuning set v2 under --warp "
                             "(one half of tuning set v3; with --tune)")
    parser.add_argument("--v5-candidate", type=int, default=None,
                        help="test set: register() with V5_CANDIDATES[i] instead of its defaults")
    parser.add_argument("--v5-combine", action="store_true",
                        help="join the tuning_v5_<warp>*.json halves into tuning_v5.json")
    parser.add_argument("--v6", action="store_true",
                        help="score V6_CANDIDATES (the annealing iterations) on tuning set v2 "
                             "under --warp (with --tune)")
    parser.add_argument("--v6-candidate", type=int, default=None,
                        help="test set: register() with V6_CANDIDATES[i]")
    parser.add_argument("--v6-combine", action="store_true",
                        help="join the tuning_v6_<warp>*.json halves into tuning_v6.json")
    parser.add_argument("--candidates", default=None,
                        help="comma-separated indices of V3/V4/V5_CANDIDATES (with --tune)")
    parser.add_argument("--buckets", action="store_true",
                        help="compile counts and padding cost of a stream of sizes")
    parser.add_argument("--cost", action="store_true",
                        help="warm time of the default against the v3 defaults (hard, n = 500)")
    parser.add_argument("--bucket-timing", action="store_true",
                        help="with --buckets: default / coarse / exact warm times, interleaved")
    parser.add_argument("--bucket-rule", choices=("default", "coarse"), default="default",
                        help="with --buckets: coarse pads the source like the target")
    parser.add_argument("--cpd-python", default=None,
                        help="a Python interpreter with pycpd and probreg (optional baselines)")
    parser.add_argument("--quick", action="store_true", help="a quarter of the cases")
    parser.add_argument("--sizes", default=None, help="comma-separated subset of n (test set)")
    parser.add_argument("--conditions", default=None, help="comma-separated subset of conditions")
    parser.add_argument("--families", default=None, help="comma-separated subset of families")
    parser.add_argument("--units", default=None, help="m or mm: only these units (test set)")
    parser.add_argument("--cpd-only", action="store_true", help="run only the CPD baselines")
    parser.add_argument("--cpd-variants", default=None, help="CPD variants for n >= 2000")
    parser.add_argument("--cpd-from", default=None,
                        help="reuse the CPD results of earlier accuracy JSON files (comma-separated)")
    parser.add_argument("--reuse-from", default=None,
                        help="reuse the floor and lfd columns of earlier accuracy JSON files")
    parser.add_argument("--tag", default="", help="suffix of the output file names")
    parser.add_argument("--warp", choices=tuple(WARPS), default="gauss",
                        help="the known warp's family: gauss (the first, default) or barr "
                             "(Barr's bend, twist, taper; files named _barr)")
    parser.add_argument("--model-floors", action="store_true",
                        help="oracle TPS vs Gaussian-kernel fits (model_floors[_barr].json)")
    parser.add_argument("--machine", default="development CPU, 2 cores (x86_64), no GPU",
                        help="the machine, for the JSON")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                      "accuracy"))
    parser.add_argument("--merge", default=None,
                        help="comma-separated accuracy JSON files to merge into --merge-out")
    parser.add_argument("--merge-out", default=None, help="output path without extension")
    args = parser.parse_args(argv)
    if args.merge:
        merge_tables(args.merge.split(","), args.merge_out)
        return 0
    if args.cost:
        default_cost(args.out, tag=args.tag)
        return 0
    if args.model_floors:
        model_floor_table(args.out, args.warp, tag=args.tag)
        return 0
    if args.buckets and args.bucket_timing:
        bucket_timing(args.out, tag=args.tag)
        return 0
    if args.buckets:
        buckets(args.out, rule=args.bucket_rule, tag=args.tag)
        return 0
    if args.v5_combine:
        combine_v5(args.out)
        return 0
    if args.v6_combine:
        combine_v5(args.out, round_=6)
        return 0
    only = None if args.candidates is None else [int(v) for v in args.candidates.split(",")]
    if args.tune and (args.v5 or args.v6):
        tune_v5(args.out, args.warp, args.quick, only, round_=6 if args.v6 else 5)
        return 0
    if args.tune and args.v4:
        tune_v4(args.out, args.quick, only)
        return 0
    if args.tune and args.v3:
        tune_v3(args.out, args.quick, only)
        return 0
    if args.tune:
        tune(args.out, args.passes, args.quick, args.refine, args.v2)
        return 0
    return evaluate(args)


if __name__ == "__main__":
    sys.exit(main())
