"""The erasing task's demonstrations: programmatic wipes, recorded in MJX.

:func:`record_demonstrations` gives 5 programmatic demonstrations with
natural variation (lateral start offset, speed, pressing depth).  Each is
*recorded* as seed 001 describes: the commanded tool trajectory is replayed in
MJX with the default (high) PD gains, and the recording keeps the observed tool
poses and the end-effector wrench obtained from the joint torques,
``w = (J J^T)^{-1} J tau`` (the wrench whose ``J^T w`` is the applied torque;
gravity is compensated, so at rest this is the force the robot exerts on the
board).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import numpy as np

from tpsn_jax.sim import erasing_control as control
from tpsn_jax.sim import erasing_rollout as rollout
from tpsn_jax.sim import erasing_scene as scene
from tpsn_jax.sim import insertion

N_WAYPOINTS = 84  # 4.2 s episodes at 20 Hz (the longest demo fits)
HOLD = 0.25  # s at rest before and after each demo (recorded forces start and end static)
WIPE_Y = (-0.06, -0.34)  # where the demos wipe (2 cm beyond both ends of the marks)
APPROACH_HEIGHT = 0.04
# tool pointing down: approach (x) along -z, fingers close along world y
DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


class DemoSpec(NamedTuple):
    """The natural variation of one demonstration.

    Attributes:
      shift: ``(2,)`` lateral (x, y) offset of the whole wipe (m).
      speed: wipe speed factor (1 = the 2 s nominal wipe).
      depth: how far below the board's top face the eraser's face is
        commanded while wiping (m); sets the pressing force.
    """

    shift: tuple
    speed: float
    depth: float


DEMO_SPECS = (
    DemoSpec((0.0, 0.0), 1.0, 0.005),
    DemoSpec((0.008, -0.006), 0.85, 0.008),
    DemoSpec((-0.007, 0.005), 1.15, 0.003),
    DemoSpec((0.004, 0.008), 0.92, 0.006),
    DemoSpec((-0.005, -0.008), 1.08, 0.004),
)


def tool_height_for_contact(board_top, grasp_height=0.0):
    """Tool-point z (m) at which the eraser's face just touches a board top at ``board_top``."""
    return board_top + scene.ERASER_DEPTH - grasp_height + scene.ERASER_HALF[0]


def commanded_poses(spec: DemoSpec, n_waypoints: int = N_WAYPOINTS):
    """A demonstration's commanded tool poses at 20 Hz and its length.

    Hold (``HOLD``), approach from ``APPROACH_HEIGHT`` above the start (0.5 s),
    press (0.3 s), wipe along ``-y`` (``2 / speed`` s), lift (0.4 s), hold
    (``HOLD``, inside the demo's length), then hold on.

    Returns:
      ``(poses (n_waypoints, 4, 4), length)``: poses past ``length`` repeat
      the last one.
    """
    dx, dy = spec.shift
    z_touch = tool_height_for_contact(scene.BOARD_TOP)
    z_press = z_touch - spec.depth
    x = scene.PATH_X + dx
    y0, y1 = WIPE_Y[0] + dy, WIPE_Y[1] + dy
    t_wipe = 2.0 / spec.speed
    up0, up1 = (x, y0, z_touch + APPROACH_HEIGHT), (x, y1, z_touch + APPROACH_HEIGHT)
    keys = [(0.0, up0), (HOLD, up0), (HOLD + 0.5, (x, y0, z_press)),
            (HOLD + 0.8, (x, y0, z_press)), (HOLD + 0.8 + t_wipe, (x, y1, z_press)),
            (HOLD + 1.2 + t_wipe, up1)]
    length = int(np.ceil((keys[-1][0] + HOLD) / scene.CONTROL_DT)) + 1
    if length > n_waypoints:
        raise ValueError(f"n_waypoints must be >= {length} for this demo, got {n_waypoints}")
    times = np.minimum(np.arange(n_waypoints) * scene.CONTROL_DT, keys[-1][0])
    kt = np.array([k[0] for k in keys])
    kp = np.array([k[1] for k in keys])
    pos = np.stack([np.interp(times, kt, kp[:, i]) for i in range(3)], axis=1)
    poses = np.tile(np.eye(4), (n_waypoints, 1, 1))
    poses[:, :3, :3] = DOWN
    poses[:, :3, 3] = pos
    return poses, length


class Demonstrations(NamedTuple):
    """The recorded demonstrations (``K`` demos, ``W`` control steps).

    Attributes:
      specs: the :class:`DemoSpec` of each.
      commanded: ``(K, W, 4, 4)`` commanded tool poses.
      poses: ``(K, W, 4, 4)`` observed tool poses (the kinematic demonstration).
      forces, torques: ``(K, W, 3)`` end-effector force (N) / torque (N m)
        from the joint torques of the high-gain replay.
      lengths: ``(K,)`` valid control steps.
      clouds: ``(K, n, 3)`` board points of each demo scene.
      force: ``(K, S)`` normal force of the replay; erased: ``(K, S)`` erased
        fraction of the replay over time.
      ik_error: ``(K,)`` worst IK position error (m).
    """

    specs: tuple
    commanded: np.ndarray
    poses: np.ndarray
    forces: np.ndarray
    torques: np.ndarray
    lengths: np.ndarray
    clouds: np.ndarray
    force: np.ndarray
    erased: np.ndarray
    ik_error: np.ndarray


def record_demonstrations(specs=DEMO_SPECS, bucket: Optional[int] = None,
                          model: Optional[insertion.SceneModel] = None) -> Demonstrations:
    """Replays each demo's commanded trajectory with the default gains and records it.

    Args:
      specs: the demonstrations' variations.
      bucket: batch size of the compiled IK / physics programs (default
        ``len(specs)``); pad to share one compile with the test batch.
      model: the scene (default :func:`tpsn_jax.sim.erasing_scene.build_model`).

    Returns:
      :class:`Demonstrations`.
    """
    model = scene.build_model() if model is None else model
    k = len(specs)
    bucket = k if bucket is None else bucket
    cmd, lengths = zip(*(commanded_poses(s) for s in specs))
    cmd = np.stack(cmd).astype(np.float32)
    planned = control.plan_jit(model.chain, rollout.pad_batch(cmd, bucket))
    q, _, perr = (np.asarray(a)[:k] for a in planned)
    ctrl = control.stack([control.kinematic_controller(qq) for qq in q])
    zeros3 = np.zeros((k, 3), np.float32)
    rec = rollout.rollout_program(model.mjx)(*rollout.pad_batch(
        (ctrl, np.zeros(k, np.float32), zeros3), bucket))
    mk = np.broadcast_to(scene.marks().astype(np.float32), (bucket, scene.N_MARKS, 3))
    erased, _ = rollout.metrics_jit(rec, mk)
    rec = jax.tree.map(lambda a: np.asarray(a)[:k], rec)
    clouds = np.stack([scene.board_cloud() for _ in specs]).astype(np.float32)
    return Demonstrations(tuple(specs), cmd, rec.tool_pose, rec.wrench[..., :3],
                          rec.wrench[..., 3:], np.asarray(lengths), clouds, rec.force,
                          np.asarray(erased)[:k], perr.max(axis=1))
