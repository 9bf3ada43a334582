r"""Seed 000 §V-C: demonstrations on a flat table, executed on a curved one (Fig. 6).

A rope (knot tying, a library of demonstrations) and a towel (folding, three
demonstrations) are grasped on a flat table in the demonstrations and on the
top of a sinusoid in the test scenes.  Each test scene's demonstration is
chosen by registration cost through the demonstration bank, its grasp
trajectory is transferred with TPS-RPM, TPS-RPM then TPSN, TPS-RPMA and
TPSN-RPM, and the transferred grasp is measured kinematically (approach
direction against the table's normal, grasp point against the intended object
point, finger penetration) and executed with a free PR2-like gripper in
MuJoCo's C simulator (``mujoco.rollout``).  Scenes and observations:
:mod:`tpsn_jax._src.curved_scenes`.

**Protocol** (fixed before any transfer was run; each choice with the sentence
of seed 000 §V-C, or the physical reason, it comes from):

* Table: "The shape of the curved table is the top of a sinusoid with an
  amplitude of [?].86cm and a half period of [?]1.44cm" (the OCR lost one
  character before each number: ``o`` + line break + ``.86cm``, and
  ``oB1.44cm`` where the OCR merges "f" and a digit into one glyph, as in
  ``obcm`` for the PCA window).  We take **A = 2.86 cm and P = 31.44 cm** as
  the paper's: 31.44 cm because ``B`` is the OCR's rendering of "f 3" (and
  1.44 cm would be a corrugation, not a table), 2.86 cm because the lost
  digit must give a table whose tilt is visible in Fig. 6's photographs
  (0.86 cm tilts it by at most 4.9 deg) and on which a rope and a towel
  still lie (5.86 cm: 30 deg), leaving 1.86-4.86; we take the middle, 2.86
  (16 deg).  Since the digit is a guess, the sweep covers **every** reading:
  amplitudes {0, 0.86, 1.86, 2.86, 3.86, 4.86, 5.86} cm (0-6 cm) and half
  periods {20, 25, 31.44, 35, 40} cm.  The sinusoid varies along y (the
  paper does not say along which axis): the crest runs away from the robot
  in front of its right arm (``curved_scenes.CREST_Y``).
* Objects: "rope and towel in a different configuration": the rope is a
  60 cm chain of 2.5 cm capsules (1.2 cm thick) in a random smooth layout
  (a loose arc, S or hook: ``curved_scenes.rope_layout``) within a 36 x 52 cm
  box; the towel (30 x 42 cm) is in one of the three stages of the task,
  each with its pose and size varied (+-4 cm, +-20 deg, +-5 %).  Both lie on
  the table without stretching (the surface is developable).  The workspace
  is centred 57 cm in front of the robot, where the PR2's right arm reaches
  top grasps (up to x = 75 cm at table height).
* Demonstrations: "The demonstrations ... were performed on a flat surface
  and the grippers approached the table in a direction roughly
  perpendicular to the table": top grasps on the flat table, descending 10 cm
  along the table normal, closing, lifting 10 cm.  Rope: "the library of
  demonstrations containing 148 demonstrations" -> **148** rope layouts, each
  grasped a fifth of the rope from an end (knot tying starts by picking up
  one end); towel: "a library of 3 demonstrations one for each segment of
  the task (fold in half, fold one third and fold the last third)" -> one
  corner grasp per stage (1.5 cm inside the corner on its bisector).
* Demonstration selection: "a quality score for the non-rigid registration
  is used to determine the best matching training scene" (§I): bidirectional
  TPS-RPM of the test cloud against every demonstration in one batched call
  (:func:`tpsn_jax.tps_rpm_bij` with ``batch="sources"``), lowest total cost
  wins; the same selection for every method.
* Observation: "The points were those of the object" (colour filtered: here
  the object's own visible surface), "The normal sites were table points that
  were within 5cm of any object point", "The surface normal at each of those
  sites was computed using principal component analysis (PCA) with a window
  radius of 5cm", "The rope and towel [points] were downsampled using a voxel
  size of [?]cm and [?].5cm respectively and the table normals were
  downsampled using a voxel size of 6cm for both tasks".  Voxels: rope
  **2.5 cm** (the lost digit; lfd downsamples this library's clouds with
  ``DS_SIZE = 0.025``), towel **3.5 cm** (the lost digit of "[?].5cm", which
  "respectively" makes differ from the rope's; 3.5 cm keeps the towel cloud
  near lfd's 150-point clouds), table normals **6 cm**.  PCA normals are
  oriented towards the PR2's head camera; every site's sign is then decided
  (``Observation.ambiguous`` is 0 in every scene, checked), so no method runs
  with ``sign_invariant`` (a TPSN-RPM ``sign_invariant=True`` row checks that
  it changes nothing).
* Methods and hyper-parameter rules (the insertion protocol's,
  :mod:`tpsn_jax.sim.experiment`, the same for every method): **one rotation
  prior for all**, isotropic 1e-4: the object points lie on a table, so the
  affine part's column along the table normal is not determined by them at
  all (the insertion protocol's "none" leaves the fit singular here), and
  the smallest isotropic prior fixes it without favouring either answer;
  lfd's z-stiff prior (1e-4, 1e-4, 1e-1), which resists exactly the tilt in
  question, is the labelled variant ``rot_prior="lfd"`` for all four methods.
  Temperatures: initial 3e-2 m^2 (a tenth of the largest squared distance,
  the reference's advice: the objects span ~55 cm), final **1e-5 m^2**
  (sqrt(T) = 3 mm, below a quarter of either voxel size, so that the final
  correspondences resolve the point spacing), initial bend 0.1, final bend
  {1e-4, 1e-3, 1e-2} (TPS units for both kernels), outlier prior 0.1.  The
  normal methods add: TPS-RPM then TPSN ``beta`` {1e-3, 1e-2, 1e-1} m^2;
  TPS-RPMA ``eps`` {0.5, 1, 2} cm; TPSN-RPM ``beta_final`` {1e-3, 1e-2, 1e-1}
  (``beta_init = beta_final / 100``), normal temperature 0.5 -> 0.05.  The
  **headline setting** of each method is the middle of its grid (final bend
  1e-3, ``beta`` / ``beta_final`` 1e-2, ``eps`` 1 cm), declared here; every
  grid setting is scored kinematically and the tables report how many
  settings meet each claim.
* Metrics (kinematic, every setting): the angle between the transferred
  grasp pose's approach axis (the tool's z axis, kept exactly by the
  ``"cross"`` orthonormalisation) and the table normal under the grasp point
  ("the direction is perpendicular to the new curvature of the table"), the
  same axis against the vertical ("vertical as in the demonstration"), the
  grasp point's distance to the intended object point (rope: a fifth of the
  rope from either end, whichever is nearer, since the ends look alike;
  towel: the stage's corner), the commanded finger penetration (the open
  fingers' lowest corner below the table at the commanded grasp pose) and
  the PR2 right arm's reach of the grasp pose (DLS IK on the arm's chain,
  best of several seeds: reached within 5 mm and 3 deg).
* Execution ("fingers reach the grasp pose without penetrating the table and
  close around the object"; headline settings): a free gripper with the
  PR2's finger geometry (4 cm opening, 8 mm thick, 16 mm wide pads), welded
  softly to a mocap target that follows the transferred waypoints (a stiff
  position-controlled wrist: it holds its commanded orientation within about
  a degree against the table), fingers on position servos, the table a set
  of 1 cm box strips following the sinusoid, the rope a dynamic capsule chain
  (the towel is not simulated: its corner pinch is judged geometrically from
  the simulated finger poses).  A free gripper rather than the PR2 arm: the
  arm's reach is reported separately, and a free gripper isolates the
  approach from the arm's tracking.  Per episode: *reached* = the tool point
  within 5 mm of the commanded grasp position when the fingers start to
  close (the table did not block it); *penetration* = the deepest finger
  corner below the table surface during the approach; rope *held* = at the
  end of the lift the rope passes within 1.5 cm of the tool point and its
  nearest point rose at least 5 cm; towel *pinch* = when closing starts both
  fingertips are within 4 mm of the table and the intended corner lies
  between the pads; *feasible* = reached and held (pinch); **success** =
  feasible and a grasp error of at most 2 cm.
* Reporting: angles are averaged over the *tilted* scenes (amplitude >= 1.86
  cm, where the table under a grasp tilts by up to 10-30 deg); a grid
  setting's approach counts as perpendicular (vertical) when its mean angle
  to the table normal (to the vertical) over those scenes is at most 3 deg.
  Registration time: one un-batched, compiled registration of a scene on the
  paper's table, mean and std of 10 runs, and the per-registration time of
  the batched runs; selection time: per test scene, after compilation.

Only this module's :func:`run` executes the experiment; the benchmark
``benchmarks/curved_table.py`` writes the tables, JSON and figures.
"""

from __future__ import annotations

import functools
import itertools
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

import tpsn_jax as tj
from tpsn_jax._src import curved_scenes as cs
from tpsn_jax.sim import methods as method_table
from tpsn_jax.sim import mujoco_physics

PAPER_AMPLITUDE = 0.0286
PAPER_HALF_PERIOD = 0.3144
AMPLITUDES = (0.0, 0.0086, 0.0186, 0.0286, 0.0386, 0.0486, 0.0586)
HALF_PERIODS = (0.20, 0.25, 0.3144, 0.35, 0.40)
ROT_PRIORS = {"isotropic": 1e-4, "lfd": (1e-4, 1e-4, 1e-1)}
POINT = dict(temp_init=3e-2, temp_final=1e-5, bend_init=0.1, outlier_prior=0.1)
NORMAL = dict(normal_temp_init=0.5, normal_temp_final=0.05)
BENDS = (1e-4, 1e-3, 1e-2)
BETAS = (1e-3, 1e-2, 1e-1)
EPSS = (0.005, 0.01, 0.02)
LIBRARY_SIZE = 148

REACH_TOL = 0.005  # tool point within this of the commanded grasp position when closing starts
HOLD_RADIUS = 0.015  # the rope passes within this of the tool point after the lift
MIN_LIFT = 0.05  # the held rope point rose at least this much
PINCH_HEIGHT = 0.004  # both fingertips within this of the table when closing starts (towel)
GRASP_TOL = 0.02  # success needs the grasp within this of the intended object point
IK_POS_TOL = 0.005
IK_ROT_TOL_DEG = 3.0


def grids(mode: str = "full") -> dict:
    """Hyper-parameter settings per method (a list of dicts); ``"toy"``: headline only."""
    bends = BENDS if mode == "full" else (1e-3,)
    betas = BETAS if mode == "full" else (1e-2,)
    epss = EPSS if mode == "full" else (0.01,)
    return {
        "tps-rpm": [dict(bend_final=b) for b in bends],
        "tps-rpm-then-tpsn": [dict(bend_final=b, beta=x) for b in bends for x in betas],
        "tps-rpma": [dict(bend_final=b, eps=e) for b in bends for e in epss],
        "tpsn-rpm": [dict(bend_final=b, beta_final=x, beta_init=x / 100) for b in bends
                     for x in betas],
    }


def headline(method: str, grid: list) -> int:
    """Index of the method's headline setting in ``grid`` (final bend 1e-3, beta 1e-2, eps 1 cm)."""
    want = dict(bend_final=1e-3, beta=1e-2, beta_final=1e-2, eps=0.01)
    for i, g in enumerate(grid):
        if all(np.isclose(v, want[k]) for k, v in g.items() if k in want):
            return i
    raise ValueError(f"no headline setting in the {method} grid")


def settings(mode: str, task: str):
    """Amplitudes, half periods (m) and test scenes per (amplitude, half period) cell."""
    if mode == "toy":
        return (0.0, 0.0586), (PAPER_HALF_PERIOD,), 1
    if mode == "quick":
        return (0.0, 0.0286, 0.0586), (PAPER_HALF_PERIOD,), 3 if task == "towel" else 4
    return AMPLITUDES, HALF_PERIODS, 6 if task == "towel" else 8


# ---- scenes and observations --------------------------------------------------------------------
def evaluation_scenes(task: str, amplitudes, half_periods, per_cell: int, seed: int = 1):
    """Test scenes: ``per_cell`` per (amplitude, half period), layouts drawn with ``seed``.

    Returns:
      ``(scenes, cells)``: a list of :class:`~tpsn_jax._src.curved_scenes.Scene`
      and the ``(amplitude, half_period)`` of each.
    """
    rng = np.random.default_rng(seed)
    scenes, cells = [], []
    for amp, per in itertools.product(amplitudes, half_periods):
        table = cs.Table(float(amp), float(per))
        for i in range(per_cell):
            if task == "rope":
                layout = cs.drape_rope(table, cs.rope_layout(rng))
                scenes.append(cs.Scene("rope", table, layout))
            else:
                stage = i % len(cs.TOWEL_STAGES)
                scenes.append(cs.Scene("towel", table, cs.towel_layout(rng, stage), stage))
            cells.append((float(amp), float(per)))
    return scenes, cells


def demonstrations(task: str, library_size: int = LIBRARY_SIZE, seed: int = 0):
    """The task's demonstrations (rope: ``library_size`` layouts; towel: the three stages)."""
    return cs.rope_library(library_size, seed) if task == "rope" else cs.towel_demos()


class Padded:
    """Observations padded into masked arrays (float32): points, sites, normals and masks."""

    def __init__(self, observations, n_size=None, k_size=None):
        self.n = n_size or tj.clouds.bucket_size(max(len(o.points) for o in observations))
        self.k = k_size or tj.clouds.bucket_size(max(len(o.sites) for o in observations))
        pts = tj.clouds.pad_clouds([o.points for o in observations], size=self.n)
        sites = tj.clouds.pad_clouds([o.sites for o in observations], size=self.k)
        nrm = tj.clouds.pad_clouds([o.normals for o in observations], size=self.k)
        self.points, self.mask = pts.points, pts.mask
        self.sites, self.site_mask, self.normals = sites.points, sites.mask, nrm.points

    def take(self, idx):
        """The rows ``idx`` as a tuple ``(x, mask, sites, normals, site_mask)``."""
        return (self.points[idx], self.mask[idx], self.sites[idx], self.normals[idx],
                self.site_mask[idx])


# ---- demonstration selection ---------------------------------------------------------------------
def select_demos(demo_obs, test_obs, rot_coef=ROT_PRIORS["isotropic"], bend_final=1e-3):
    """Each test scene's demonstration: the lowest bidirectional TPS-RPM cost in the bank.

    Args:
      demo_obs, test_obs: lists of :class:`~tpsn_jax._src.curved_scenes.Observation`.
      rot_coef: the protocol's rotation prior.
      bend_final: final bend of the selection registrations.

    Returns:
      dict: ``index`` ``(b,)`` chosen demonstrations, ``cost`` ``(b, k)`` total
      costs, ``prepare_s`` (placing the padded demonstration batch), ``compile_s``
      (first registration's compile), ``select_s`` ``(b,)`` seconds per test
      scene after compilation, ``machine``.
    """
    size = tj.clouds.bucket_size(max(max(len(o.points) for o in demo_obs),
                                     max(len(o.points) for o in test_obs)))
    pad = tj.clouds.pad_clouds([o.points for o in demo_obs], size=size)
    t0 = time.perf_counter()
    demos = tj.Cloud(jnp.asarray(pad.points), jnp.asarray(pad.mask))
    jax.block_until_ready(demos.points)
    prepare_s = time.perf_counter() - t0
    kw = dict(temp_init=POINT["temp_init"], temp_final=POINT["temp_final"],
              bend_init=POINT["bend_init"], bend_final=bend_final,
              outlier_prior=POINT["outlier_prior"], rot_coef=rot_coef)
    tpad = tj.clouds.pad_clouds([o.points for o in test_obs], size=size)
    select = lambda y, ym: tj.tps_rpm_bij(demos, tj.Cloud(y, ym), batch="sources", **kw)  # noqa: E731
    t0 = time.perf_counter()
    jax.block_until_ready(select(tpad.points[0], tpad.mask[0]).cost)
    compile_s = time.perf_counter() - t0
    costs, secs = [], []
    for y, ym in zip(tpad.points, tpad.mask):
        t0 = time.perf_counter()
        res = select(y, ym)
        cost = np.asarray(jax.block_until_ready(jnp.sum(res.cost, axis=-1)))
        secs.append(time.perf_counter() - t0)
        costs.append(cost)
    costs = np.asarray(costs)
    costs = np.where(np.isfinite(costs), costs, np.inf)
    return dict(index=np.argmin(costs, axis=1), cost=costs, prepare_s=prepare_s,
                compile_s=compile_s, select_s=np.asarray(secs), demos=len(demo_obs), size=size)


# ---- transfer ------------------------------------------------------------------------------------
def _warp(method, fixed, x, xm, xs, xu, xsm, y, ym, ys, yv, ysm, poses, hp):
    kw = dict(POINT, **fixed, **hp)
    if method == "tps-rpm":
        f = method_table.register(method, x, y, x_mask=xm, y_mask=ym, **kw)
    else:
        nk = dict(x_mask=xm, y_mask=ym, x_normal_mask=xsm, y_normal_mask=ysm, **kw)
        if method == "tpsn-rpm":
            nk = dict(NORMAL, **nk)
        f = method_table.register(method, x, y, xs, xu, ys, yv, **nk)
    return tj.warp_poses(f, poses)


@functools.lru_cache(maxsize=32)
def _warp_program(method: str, fixed_items: tuple):
    fixed = dict(fixed_items)
    return jax.jit(jax.vmap(functools.partial(_warp, method, fixed)))


def transfer(method: str, demo: tuple, test: tuple, poses, hyper: dict, *, rot_prior="isotropic",
             sign_invariant=False, chunk: int = 64):
    """Transfers demonstration trajectories to test scenes with ``method``, in chunks.

    Args:
      method: one of :data:`tpsn_jax.sim.methods.METHODS`.
      demo, test: ``(x, mask, sites, normals, site_mask)`` batched arrays ``(B, ...)``
        (:meth:`Padded.take`).
      poses: ``(B, W, 4, 4)`` demonstrated tool poses.
      hyper: dict of ``(B,)`` hyper-parameter arrays (the method's grid keys).
      rot_prior: key of :data:`ROT_PRIORS`.
      sign_invariant: TPSN-RPM / then-TPSN only.
      chunk: registrations per compiled call (the last chunk is padded).

    Returns:
      ``(warped (B, W, 4, 4) numpy, seconds)``: ``compile`` (the first call
      less a compiled chunk's time), ``run`` (the compiled chunks) and
      ``per_registration`` (``run`` over the valid registrations it covers).
    """
    method_table.check(method)
    if rot_prior not in ROT_PRIORS:
        raise ValueError(f"rot_prior must be one of {sorted(ROT_PRIORS)}, got {rot_prior!r}")
    if len(demo) != 5 or len(test) != 5:
        raise ValueError("demo and test must be (x, mask, sites, normals, site_mask) tuples")
    b = len(poses)
    if any(len(a) != b for a in demo + test) or any(len(v) != b for v in hyper.values()):
        raise ValueError(f"every demo, test and hyper entry needs the batch size of poses ({b})")
    fixed = dict(rot_coef=ROT_PRIORS[rot_prior])
    if sign_invariant and method in ("tpsn-rpm", "tps-rpm-then-tpsn"):
        fixed["sign_invariant"] = True
    fixed = tuple(sorted((k, v if not isinstance(v, tuple) else tuple(v)) for k, v in fixed.items()))
    prog = _warp_program(method, fixed)
    chunk = min(chunk, b)
    as_input = lambda a: np.asarray(a, bool if np.asarray(a).dtype == bool else np.float32)
    args = [as_input(a) for a in demo + test] + [np.asarray(poses, np.float32)]
    hyp = {k: np.asarray(v, np.float32) for k, v in hyper.items()}
    outs = []
    first = run = 0.0
    for lo in range(0, b, chunk):
        n = min(chunk, b - lo)
        pad = lambda a: np.concatenate([a[lo:lo + n], np.repeat(a[lo + n - 1:lo + n], chunk - n, 0)])
        call = [jnp.asarray(pad(a)) for a in args] + [{k: jnp.asarray(pad(v)) for k, v in hyp.items()}]
        t0 = time.perf_counter()
        out = np.asarray(jax.block_until_ready(prog(*call)))
        if lo == 0:
            first = time.perf_counter() - t0
        else:
            run += time.perf_counter() - t0
        outs.append(out[:n])
    timed = b - chunk  # valid registrations in the chunks after the first
    if timed <= 0:  # one chunk: call it again, compiled
        t0 = time.perf_counter()
        jax.block_until_ready(prog(*call))
        run, timed = time.perf_counter() - t0, b
    secs = dict(compile=max(first - run * chunk / timed, 0.0), run=run,
                per_registration=run / timed)
    return np.concatenate(outs), secs


# ---- kinematic metrics ---------------------------------------------------------------------------
def _finger_corners(pose_44, opening=cs.FINGER_GAP):
    """``(16, 3)`` world corners of the two open finger boxes at a tool pose."""
    fx, fw, fl = cs.FINGER_HALF
    off = opening / 2 + fx
    zc = cs.TIP_AHEAD - fl
    signs = np.array(list(itertools.product((-1, 1), repeat=3)), float)
    local = []
    for side in (-1.0, 1.0):
        local.append(np.array([side * off, 0.0, zc]) + signs * np.array([fx, fw, fl]))
    local = np.concatenate(local)
    return local @ pose_44[:3, :3].T + pose_44[:3, 3]


def depth_below(table: cs.Table, pts):
    """Depth of points below the table surface (m; negative above): the vertical gap times the
    normal's z component, the distance along the normal to first order (error ``O(h^2 k)``)."""
    pts = np.asarray(pts, float)
    h = table.height(pts[..., 1])
    cosang = table.normal(pts[..., 1])[..., 2]
    return (h - pts[..., 2]) * cosang


def kinematic_metrics(scene: cs.Scene, grasp_44: np.ndarray) -> dict:
    """Approach angles, grasp error and commanded penetration of one transferred grasp pose."""
    table = scene.table
    approach = grasp_44[:3, 2] / np.linalg.norm(grasp_44[:3, 2])
    normal = table.normal(grasp_44[1, 3])
    targets, _, _ = cs.grasp_targets(scene)
    err = np.linalg.norm(targets - grasp_44[:3, 3], axis=1)
    i = int(np.argmin(err))
    horiz = np.linalg.norm((targets[i] - grasp_44[:3, 3])[:2])
    ang = lambda a, b: float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))
    return dict(angle_normal_deg=ang(-approach, normal), angle_vertical_deg=ang(-approach,
                                                                                  np.eye(3)[2]),
                table_tilt_deg=float(table.tilt_deg(grasp_44[1, 3])),
                grasp_error_m=float(err[i]), grasp_error_xy_m=float(horiz), target=i,
                commanded_penetration_m=float(max(0.0, depth_below(
                    table, _finger_corners(grasp_44)).max())))


# ---- PR2 reach -----------------------------------------------------------------------------------
# IK seeds: top-down postures of the right arm in front of the table (found by a multi-start
# DLS search from the joint box; the best of them is kept per pose)
IK_SEEDS = ((-0.5, 0.3, -1.5, -1.6, 1.4, -1.2, 0.0), (-0.2, 0.2, -1.3, -1.9, 1.6, -1.0, 0.0),
            (-0.8, 0.4, -1.8, -1.4, 1.2, -1.4, 0.0), (0.1, 0.3, -1.0, -1.7, 1.8, -1.1, 0.0),
            (-0.4, 0.6, -1.6, -1.2, 1.3, -1.5, 1.5), (-0.3, 0.1, -0.4, -1.9, 0.3, -1.1, -1.6))


def _pr2_tool(pose_44):
    """Our tool frame (z approach, x closing) -> the PR2 tool frame (x approach, y closing)."""
    r = pose_44[..., :3, :3]
    return jnp.concatenate([jnp.stack([r[..., 2], r[..., 0], r[..., 1]], axis=-1),
                            pose_44[..., :3, 3:]], axis=-1)


@functools.partial(jax.jit, static_argnums=0)
def _ik_errors(chain, poses_b44, seeds_s7):
    from tpsn_jax.sim import kinematics

    def one(pose, seed):
        target = jnp.concatenate([_pr2_tool(pose), jnp.eye(4, dtype=pose.dtype)[3:]], axis=0)
        q, perr, rerr = kinematics.inverse_kinematics(chain, target[None], seed, first_iters=300)
        return perr[0], rerr[0]

    perr, rerr = jax.vmap(lambda p: jax.vmap(lambda s: one(p, s))(seeds_s7))(poses_b44)
    best = jnp.argmin(perr + 0.05 * rerr, axis=1)
    take = lambda a: jnp.take_along_axis(a, best[:, None], axis=1)[:, 0]
    return take(perr), take(rerr)


def pr2_reach(grasp_b44, chain=None) -> dict:
    """Whether the PR2 right arm reaches each grasp pose (best of :data:`IK_SEEDS`).

    ``chain`` is the arm's :class:`~tpsn_jax.sim.kinematics.Chain` (default:
    :func:`~tpsn_jax.sim.kinematics.pr2_chain`).

    Returns:
      dict of ``(B,)`` arrays: ``reach_pos_m``, ``reach_rot_deg``, ``reachable``.
    """
    poses = jnp.asarray(np.asarray(grasp_b44, np.float32))
    if chain is None:
        from tpsn_jax.sim import kinematics

        chain = kinematics.pr2_chain()
    perr, rerr = _ik_errors(chain, poses, jnp.asarray(IK_SEEDS, jnp.float32))
    perr, rdeg = np.asarray(perr), np.degrees(np.asarray(rerr))
    return dict(reach_pos_m=perr, reach_rot_deg=rdeg,
                reachable=(perr <= IK_POS_TOL) & (rdeg <= IK_ROT_TOL_DEG))


# ---- physics -------------------------------------------------------------------------------------
DT = 0.002
STEPS_PER_WAYPOINT = int(round(cs.CONTROL_DT / DT))
N_STRIPS = 72
STRIP_SPAN = 0.36  # the strips cover the crest +- this (m); nothing of the scene lies beyond
STRIP_THICK = 0.02
CLOSE_WAYPOINTS = 4  # the fingers close over this many waypoints


def _v(a):
    return " ".join(f"{float(x):.7g}" for x in np.ravel(a))


def strip_geometry(table: cs.Table):
    """``[(pos (3,), quat (4,), half_size (3,))]`` of the box strips whose top faces follow the
    table: chords of the sinusoid 1 cm apart along y."""
    ys = table.crest_y + np.linspace(-STRIP_SPAN, STRIP_SPAN, N_STRIPS + 1)
    z = table.height(ys)
    out = []
    for i in range(N_STRIPS):
        dy, dz = ys[i + 1] - ys[i], z[i + 1] - z[i]
        ang = np.arctan2(dz, dy)
        n = np.array([-np.sin(ang), np.cos(ang)])
        c = np.array([(ys[i] + ys[i + 1]) / 2, (z[i] + z[i + 1]) / 2]) - STRIP_THICK * n
        out.append((np.array([cs.WORK_X, c[0], c[1]]),
                    np.array([np.cos(ang / 2), np.sin(ang / 2), 0.0, 0.0]),
                    np.array([0.45, np.hypot(dy, dz) / 2 + 0.0005, STRIP_THICK])))
    return out


def build_mjcf(task: str, table: cs.Table) -> str:
    """The MJCF of one table with the free gripper (and the rope for ``task="rope"``).

    Collision groups: rope (contype 1) with table and fingers, fingers and
    palm (4) with table and rope, the table (2) with both; rope links do not
    collide with each other.
    """
    fx, fw, fl = cs.FINGER_HALF
    off = cs.FINGER_GAP / 2 + fx
    zc = cs.TIP_AHEAD - fl
    strips = "\n".join(f'    <geom name="strip{i}" class="table" type="box" size="{_v(s)}" '
                       f'pos="{_v(p)}" quat="{_v(q)}"/>'
                       for i, (p, q, s) in enumerate(strip_geometry(table)))
    rope = ""
    if task == "rope":
        length, r = cs.ROPE_SEGMENT, cs.ROPE_RADIUS
        for i in reversed(range(cs.ROPE_SEGMENTS)):
            joint = ('<freejoint name="rope_root"/>' if i == 0 else
                     f'<joint name="rope_j{i}" type="ball" damping="0.0005" armature="1e-5"/>')
            pos = "0 0 1" if i == 0 else f"{length} 0 0"
            rope = (f'<body name="rope{i}" pos="{pos}">{joint}<geom class="rope" type="capsule" '
                    f'fromto="0 0 0 {length} 0 0" size="{r}"/>{rope}</body>')
    return f"""<mujoco model="curved_table_{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{DT}" integrator="implicitfast" solver="Newton" iterations="8"
          ls_iterations="8" cone="pyramidal" jacobian="dense"/>
  <default>
    <geom solref="0.005 1" solimp="0.95 0.99 0.001" friction="1 0.005 0.0001"/>
    <default class="table"><geom contype="2" conaffinity="5" rgba="0.3 0.7 0.3 1"/></default>
    <default class="rope"><geom contype="1" conaffinity="2" mass="0.003" condim="3"
      friction="1 0.01 0.001" rgba="0.8 0.1 0.1 1"/></default>
    <default class="finger"><geom contype="4" conaffinity="3" condim="4"
      friction="1.5 0.01 0.001" rgba="0.3 0.3 0.35 1"/></default>
  </default>
  <worldbody>
    <light pos="{cs.WORK_X} {cs.CREST_Y} 2.0" dir="0 0 -1"/>
{strips}
    {rope}
    <body name="target" mocap="true" pos="{cs.WORK_X} {cs.CREST_Y} 1.1"/>
    <body name="gripper" pos="{cs.WORK_X} {cs.CREST_Y} 1.1" gravcomp="1">
      <freejoint name="gripper_free"/>
      <inertial pos="0 0 -0.03" mass="0.4" diaginertia="0.0004 0.0004 0.0004"/>
      <geom name="palm" class="finger" type="box" size="0.035 0.012 0.01"
            pos="0 0 {zc - fl - 0.01:.5f}"/>
      <site name="tool" pos="0 0 0" size="0.003"/>
      <body name="finger_l" pos="{off:.5f} 0 {zc:.5f}" gravcomp="1">
        <joint name="finger_l" type="slide" axis="-1 0 0" range="-0.003 0.024" damping="2"/>
        <geom name="finger_l" class="finger" type="box" size="{fx} {fw} {fl}" mass="0.02"/>
      </body>
      <body name="finger_r" pos="{-off:.5f} 0 {zc:.5f}" gravcomp="1">
        <joint name="finger_r" type="slide" axis="1 0 0" range="-0.003 0.024" damping="2"/>
        <geom name="finger_r" class="finger" type="box" size="{fx} {fw} {fl}" mass="0.02"/>
      </body>
    </body>
  </worldbody>
  <equality>
    <weld name="hold" body1="gripper" body2="target" relpose="0 0 0 1 0 0 0" solref="0.02 1"
          torquescale="10"/>
  </equality>
  <actuator>
    <position name="close_l" joint="finger_l" kp="2000" forcerange="-12 12"/>
    <position name="close_r" joint="finger_r" kp="2000" forcerange="-12 12"/>
  </actuator>
</mujoco>
"""


def build_model(task: str, table: cs.Table):
    """The compiled ``mujoco.MjModel`` of :func:`build_mjcf` for one table."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_mjcf(task, table))


def _mat2quat(r):
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(r, float).reshape(-1))
    return q


def rope_qpos(scene: cs.Scene):
    """Root position ``(3,)`` and the ``ROPE_SEGMENTS`` link quaternions (root's world
    orientation, then each ball joint's rotation relative to its parent) of a draped rope."""
    nodes = cs.rope_nodes(scene)
    seg = np.diff(nodes, axis=0)
    d = seg / np.linalg.norm(seg, axis=1, keepdims=True)
    rots = []
    for i in range(len(d)):
        n = scene.table.normal(nodes[i:i + 2, 1].mean())
        z = n - (n @ d[i]) * d[i]
        z /= np.linalg.norm(z)
        rots.append(np.stack([d[i], np.cross(z, d[i]), z], axis=1))
    quats = [_mat2quat(rots[0])] + [_mat2quat(rots[i - 1].T @ rots[i]) for i in range(1, len(rots))]
    return nodes[0], quats


def initial_state(m, scene: cs.Scene, pose0_44):
    """MuJoCo full physics state: rope on the table, gripper (and target) at ``pose0_44``."""
    import mujoco

    d = mujoco.MjData(m)
    qpos = m.qpos0.copy()
    if scene.task == "rope":
        root, quats = rope_qpos(scene)
        qpos[0:3], qpos[3:7] = root, quats[0]
        for i in range(1, cs.ROPE_SEGMENTS):
            a = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"rope_j{i}")]
            qpos[a:a + 4] = quats[i]
    a = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "gripper_free")]
    qpos[a:a + 3], qpos[a + 3:a + 7] = pose0_44[:3, 3], _mat2quat(pose0_44[:3, :3])
    d.qpos[:] = qpos
    d.mocap_pos[0], d.mocap_quat[0] = pose0_44[:3, 3], _mat2quat(pose0_44[:3, :3])
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state, spec)
    return state


def controls(poses_w44, close_index: int):
    """``(steps, 9)`` per-step controls: two finger targets, mocap position and quaternion.

    Waypoints are interpolated linearly (positions) and by normalised
    quaternion interpolation (orientations) at the physics rate; the fingers
    close over ``CLOSE_WAYPOINTS`` waypoints from ``close_index``.
    """
    w = len(poses_w44)
    k = np.arange((w - 1) * STEPS_PER_WAYPOINT)
    way = np.minimum(k // STEPS_PER_WAYPOINT, w - 1)
    nxt = np.minimum(way + 1, w - 1)
    frac = ((k % STEPS_PER_WAYPOINT) / STEPS_PER_WAYPOINT)[:, None]
    pos = poses_w44[way, :3, 3] + frac * (poses_w44[nxt, :3, 3] - poses_w44[way, :3, 3])
    qs = np.array([_mat2quat(p[:3, :3]) for p in poses_w44])
    for i in range(1, w):
        if qs[i] @ qs[i - 1] < 0:
            qs[i] = -qs[i]
    q = qs[way] + frac * (qs[nxt] - qs[way])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t = (k + 1) / STEPS_PER_WAYPOINT
    close = np.clip((t - close_index) / CLOSE_WAYPOINTS, 0.0, 1.0) * (cs.FINGER_GAP / 2 + 0.004)
    return np.concatenate([close[:, None], close[:, None], pos, q], axis=1)


def simulate(scenes, poses_bw44, close_index: int, *, nthread: Optional[int] = None,
             chunk: int = 64) -> dict:
    """Executes transferred grasps in MuJoCo's C simulator.

    Args:
      scenes: ``B`` :class:`~tpsn_jax._src.curved_scenes.Scene` (one task).
      poses_bw44: ``(B, W, 4, 4)`` transferred tool poses.
      close_index: waypoint where the fingers start closing (the grasp pose
        is held from the waypoint before the hold).
      nthread: simulation threads (default all cores).
      chunk: episodes per ``mujoco.rollout`` call.

    Returns:
      dict of ``(B,)`` numpy arrays: ``finite``, ``reached``, ``shortfall_m``,
      ``penetration_m`` (deepest finger corner below the table up to the
      close), ``held`` (rope) / ``pinch`` (towel), ``lift_m`` (rope),
      ``feasible``, and ``seconds`` (wall time).
    """
    import mujoco
    from mujoco import rollout

    poses_bw44 = np.asarray(poses_bw44, float)
    b = len(scenes)
    if b == 0 or poses_bw44.ndim != 4 or poses_bw44.shape[0] != b or poses_bw44.shape[2:] != (4, 4):
        raise ValueError(f"poses_bw44 must be (B, W, 4, 4) with B = len(scenes) = {b} > 0, got "
                         f"{poses_bw44.shape}")
    task = scenes[0].task
    if any(sc.task != task for sc in scenes) or task not in ("rope", "towel"):
        raise ValueError("scenes must all be rope scenes or all towel scenes")
    if not 1 <= close_index < poses_bw44.shape[1]:
        raise ValueError(f"close_index must be in [1, {poses_bw44.shape[1]}), got {close_index}")
    nthread = nthread or mujoco_physics.cpu_cores()
    spec = (mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS
            | mujoco.mjtState.mjSTATE_MOCAP_QUAT)
    out = {k: np.zeros(b, bool) for k in ("finite", "reached", "feasible")}
    out.update({k: np.zeros(b) for k in ("shortfall_m", "penetration_m", "lift_m")})
    out["held" if task == "rope" else "pinch"] = np.zeros(b, bool)
    close_step = close_index * STEPS_PER_WAYPOINT - 1
    t_start = time.perf_counter()
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: None)
    built = {}  # one model per distinct table of this batch
    try:
        for lo in range(0, b, chunk):
            idx = list(range(lo, min(lo + chunk, b)))
            for i in idx:
                if scenes[i].table not in built:
                    built[scenes[i].table] = build_model(task, scenes[i].table)
            models = [built[scenes[i].table] for i in idx]
            datas = [mujoco.MjData(models[0]) for _ in range(nthread)]
            init = np.stack([initial_state(models[j], scenes[i], poses_bw44[i, 0])
                             for j, i in enumerate(idx)])
            ctrl = np.stack([controls(poses_bw44[i], close_index) for i in idx])
            states, _ = rollout.rollout(models, datas, init, ctrl, control_spec=spec)
            for j, i in enumerate(idx):
                _score(out, i, scenes[i], models[j], states[j], init[j], poses_bw44[i],
                       close_index, close_step)
    finally:
        mujoco.set_mju_user_warning(previous)
    out["seconds"] = time.perf_counter() - t_start
    return out


def _score(out, i, scene, m, states, init, poses, close_index, close_step):
    import mujoco

    nq = m.nq
    times = np.concatenate([[init[0]], states[:, 0]])
    finite = bool(np.all(np.isfinite(states)) and np.all(np.diff(times) > 0))
    out["finite"][i] = finite
    if not finite:
        return
    d = mujoco.MjData(m)
    grip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "gripper")
    tool = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    fingers = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("finger_l", "finger_r")]
    half = np.asarray(cs.FINGER_HALF)
    signs = np.array(list(itertools.product((-1, 1), repeat=3)), float)

    def pose_at(step):
        d.qpos[:] = states[step, 1:1 + nq]
        mujoco.mj_kinematics(m, d)

    pen = 0.0
    for step in range(0, close_step + 1, 5):
        pose_at(step)
        for g in fingers:
            corners = d.geom_xpos[g] + (signs * half) @ d.geom_xmat[g].reshape(3, 3).T
            pen = max(pen, float(depth_below(scene.table, corners).max()))
    out["penetration_m"][i] = pen
    pose_at(close_step)
    commanded = poses[close_index - 1, :3, 3]
    shortfall = float(np.linalg.norm(d.site_xpos[tool] - commanded))
    out["shortfall_m"][i] = shortfall
    out["reached"][i] = shortfall <= REACH_TOL
    if scene.task == "rope":
        rope0 = _rope_axis(m, init[1:1 + nq])
        pose_at(len(states) - 1)
        rope1 = _rope_axis(m, d.qpos)
        tip = d.site_xpos[tool]
        dist = np.linalg.norm(rope1 - tip, axis=1)
        j = int(np.argmin(dist))
        lift = float(rope1[j, 2] - rope0[j, 2])
        out["lift_m"][i] = lift
        out["held"][i] = dist[j] <= HOLD_RADIUS and lift >= MIN_LIFT
        out["feasible"][i] = out["reached"][i] and out["held"][i]
    else:
        rot = d.xmat[grip].reshape(3, 3)
        tips = []
        for g in fingers:
            corners = d.geom_xpos[g] + (signs * half) @ d.geom_xmat[g].reshape(3, 3).T
            tips.append(-depth_below(scene.table, corners).max())  # lowest corner's height
        targets, _, _ = cs.grasp_targets(scene)
        local = rot.T @ (targets[0] - d.site_xpos[tool])
        between = (abs(local[0]) <= cs.FINGER_GAP / 2) and (abs(local[1]) <= half[1] + 0.005)
        out["pinch"][i] = bool(max(tips) <= PINCH_HEIGHT and between)
        out["feasible"][i] = out["reached"][i] and out["pinch"][i]


def _rope_axis(m, qpos):
    """``(ROPE_SEGMENTS * 5, 3)`` points along the rope axis for a configuration."""
    import mujoco

    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    pts = []
    for i in range(cs.ROPE_SEGMENTS):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"rope{i}")
        x = d.xmat[b].reshape(3, 3)[:, 0]
        for u in np.linspace(0.0, 1.0, 5, endpoint=False):
            pts.append(d.xpos[b] + u * cs.ROPE_SEGMENT * x)
    return np.asarray(pts)


# ---- the experiment ------------------------------------------------------------------------------
def _log(progress, msg):
    if progress:
        print(msg, flush=True)


def time_registration(method: str, demo: tuple, test: tuple, hp: dict, repeat: int = 10) -> dict:
    """Mean and std (s) of ``repeat`` un-batched, compiled registrations of one scene pair."""
    fixed = dict(rot_coef=ROT_PRIORS["isotropic"])
    dummy = np.tile(np.eye(4, dtype=np.float32), (1, 1, 1))

    def one(*args):
        return _warp(method, fixed, *args, dummy, {k: jnp.asarray(v, jnp.float32) for k, v in
                                                   hp.items()})

    args = [jnp.asarray(a) for a in demo + test]
    fn = jax.jit(one)
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return dict(mean_s=float(np.mean(times)), std_s=float(np.std(times)))


def run(task: str, mode: str = "full", *, library_size: Optional[int] = None, seed: int = 1,
        physics: bool = True, variants: bool = True, progress: bool = False,
        nthread: Optional[int] = None, methods=method_table.METHODS,
        time_single: bool = True) -> dict:
    """Runs the curved-table experiment for one task and returns every record.

    Args:
      task: ``"rope"`` or ``"towel"``.
      mode: ``"full"`` (the protocol), ``"quick"`` (3 amplitudes, the paper's
        half period, headline settings, a 32-demo library) or ``"toy"`` (tests).
      library_size: rope library size (default 148, quick 32, toy 6).
      seed: seed of the test scenes (the library uses seed 0).
      physics: execute the headline settings in MuJoCo.
      variants: also run the labelled variants (lfd rotation prior for all
        methods; TPSN-RPM with ``sign_invariant=True``), kinematics only.
      progress: print progress lines.
      nthread: MuJoCo threads.
      methods: a subset of :data:`tpsn_jax.sim.methods.METHODS` (tests).
      time_single: time one un-batched registration per method (:func:`time_registration`).

    Returns:
      dict with ``task``, ``mode``, ``amplitudes``, ``half_periods``,
      ``grids``, ``headline``, ``selection`` (chosen demos, costs, times),
      ``timing`` (per method), ``records`` (one per scene, method, variant
      and setting; headline rows carry the transferred ``grasp_pose``),
      ``scenes`` (each test scene's table and layout, :func:`scene_from_record`),
      ``demo_grasps`` and ``machine``.
    """
    if task not in ("rope", "towel"):
        raise ValueError(f"task must be 'rope' or 'towel', got {task!r}")
    if mode not in ("full", "quick", "toy"):
        raise ValueError(f"mode must be 'full', 'quick' or 'toy', got {mode!r}")
    if library_size is None:
        library_size = {"full": LIBRARY_SIZE, "quick": 32, "toy": 6}[mode]
    amps, pers, per_cell = settings(mode, task)
    grid = grids(mode)
    t_all = time.perf_counter()
    demos = demonstrations(task, library_size)
    _log(progress, f"[{task}] observing {len(demos)} demonstrations")
    demo_obs = [cs.observe(d.scene) for d in demos]
    scenes, cells = evaluation_scenes(task, amps, pers, per_cell, seed)
    _log(progress, f"[{task}] observing {len(scenes)} test scenes")
    test_obs = [cs.observe(s) for s in scenes]
    ambiguous = int(sum(o.ambiguous for o in demo_obs + test_obs))
    _log(progress, f"[{task}] selecting demonstrations ({ambiguous} ambiguous normals)")
    sel = select_demos(demo_obs, test_obs)
    pad = Padded(demo_obs + test_obs)
    nd = len(demos)
    chosen = sel["index"]
    demo_in = pad.take(chosen)
    test_in = pad.take(np.arange(nd, nd + len(scenes)))
    poses = np.stack([demos[i].poses for i in chosen])
    gi = demos[0].grasp_index
    close_index = demos[0].close_index
    records, timing = [], {}
    methods = tuple(methods)
    if not methods or any(m not in method_table.METHODS for m in methods):
        raise ValueError(f"methods must be a non-empty subset of {method_table.METHODS}, got "
                         f"{methods!r}")
    runs = [("protocol", m, "isotropic", False, list(range(len(grid[m])))) for m in methods]
    if variants:
        runs += [("lfd-rot-prior", m, "lfd", False, [headline(m, grid[m])]) for m in methods]
        if "tpsn-rpm" in methods:
            runs += [("sign-invariant", "tpsn-rpm", "isotropic", True,
                      [headline("tpsn-rpm", grid["tpsn-rpm"])])]
    for variant, method, rot, sign_inv, which in runs:
        b = len(scenes)
        rows = [(c, i) for c in which for i in range(b)]
        hp = {k: np.array([grid[method][c][k] for c, _ in rows]) for k in grid[method][0]}
        rep = lambda arrs: tuple(np.concatenate([a] * len(which)) for a in arrs)
        _log(progress, f"[{task}] {variant} {method}: {len(rows)} registrations")
        warped, secs = transfer(method, rep(demo_in), rep(test_in),
                                np.concatenate([poses] * len(which)), hp, rot_prior=rot,
                                sign_invariant=sign_inv)
        timing[f"{variant}/{method}"] = secs
        head = headline(method, grid[method])
        run_physics = physics and variant == "protocol"
        if head in which:
            hsl = slice(which.index(head) * b, (which.index(head) + 1) * b)
            reach = pr2_reach(warped[hsl, gi])
            sim = None
            if run_physics:
                _log(progress, f"[{task}] physics {method}: {b} episodes")
                sim = simulate(scenes, warped[hsl], close_index, nthread=nthread)
                timing[f"{variant}/{method}"]["physics_s"] = sim["seconds"]
        for r, (c, i) in enumerate(rows):
            rec = dict(task=task, variant=variant, method=method, setting=c,
                       headline=bool(c == head), scene=i, amplitude=cells[i][0],
                       half_period=cells[i][1], stage=int(scenes[i].stage), demo=int(chosen[i]),
                       **{k: float(grid[method][c][k]) for k in grid[method][c]})
            rec.update(kinematic_metrics(scenes[i], warped[r, gi]))
            if c == head:
                j = i
                rec["grasp_pose"] = np.round(warped[r, gi], 6).tolist()
                rec.update(reach_pos_m=float(reach["reach_pos_m"][j]),
                           reach_rot_deg=float(reach["reach_rot_deg"][j]),
                           reachable=bool(reach["reachable"][j]))
                if sim is not None:
                    for k, v in sim.items():
                        if k != "seconds":
                            rec[k] = v[j].item() if hasattr(v[j], "item") else v[j]
                    rec["success"] = bool(rec["feasible"] and rec["grasp_error_m"] <= GRASP_TOL)
            records.append(rec)
    nominal = int(np.argmin([abs(c[0] - PAPER_AMPLITUDE) + abs(c[1] - PAPER_HALF_PERIOD)
                             for c in cells]))
    for method in methods if time_single else ():
        h = grid[method][headline(method, grid[method])]
        timing[f"single/{method}"] = time_registration(
            method, tuple(a[nominal:nominal + 1][0] for a in demo_in),
            tuple(a[nominal:nominal + 1][0] for a in test_in), h)
    from tpsn_jax.sim import experiment

    return dict(task=task, mode=mode, library_size=library_size, seed=seed,
                amplitudes=list(map(float, amps)), half_periods=list(map(float, pers)),
                per_cell=per_cell, grids={m: grid[m] for m in methods}, methods=list(methods),
                headline={m: headline(m, grid[m]) for m in methods},
                ambiguous_normals=ambiguous, buckets=dict(points=pad.n, sites=pad.k),
                cloud_sizes=dict(points=[len(o.points) for o in test_obs],
                                 sites=[len(o.sites) for o in test_obs],
                                 demo_points=[len(o.points) for o in demo_obs]),
                selection=dict(index=chosen.tolist(), select_s=sel["select_s"].tolist(),
                               prepare_s=sel["prepare_s"], compile_s=sel["compile_s"],
                               demos=sel["demos"], bucket=sel["size"],
                               stage_match=[bool(scenes[i].stage == demos[chosen[i]].scene.stage)
                                            for i in range(len(scenes))]),
                scenes=[dict(amplitude=cells[i][0], half_period=cells[i][1], stage=int(sc.stage),
                             layout=np.round(sc.layout, 7).tolist()) for i, sc in enumerate(scenes)],
                demo_grasps=[np.round(d.poses[gi], 6).tolist() for d in demos],
                timing=timing, records=records, machine=experiment.machine_name(),
                wall_s=time.perf_counter() - t_all)


def scene_from_record(task: str, entry: dict) -> cs.Scene:
    """The :class:`~tpsn_jax._src.curved_scenes.Scene` of an entry of ``run(...)["scenes"]``."""
    return cs.Scene(task, cs.Table(entry["amplitude"], entry["half_period"]),
                    np.asarray(entry["layout"], float), int(entry["stage"]))
