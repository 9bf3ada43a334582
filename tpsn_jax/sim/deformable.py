r"""Two free grippers, demonstrations and the two controllers for the deformable tasks (seed 001 §2.6).

Shared by :mod:`tpsn_jax.sim.rope_pipe` (tightening a rope around a pipe) and
:mod:`tpsn_jax.sim.towel` (straightening and folding a towel).

**Grippers.** Both tasks are two-handed (pull the two rope ends apart; hold
two corners of a towel) and the project models only the PR2's right arm, so
the robot here is two free grippers: bodies on three orthogonal slide joints
(``x, y, z``), 1 kg each, gravity compensated, no collisions, each joint driven
by a position servo with the *default gains* :data:`SERVO_KP`,
:data:`SERVO_KV`.  A grasp is a weld (rope) or connect (towel) equality between
the gripper and the object, switched off to release.  With slide joints the
tool Jacobian is the identity, so the seed's joint-space law
``K^theta = J^T K J + K_pd`` is exactly the Cartesian one and the end-effector
wrench from the joint torques, ``(J J^T)^{-1} J tau``, is the joint force
itself (actuator plus applied force; gravity compensation excluded).

**Simulator.** MuJoCo's C engine (``mujoco.mj_step``) in a Python loop that
computes the controller's joint force every physics step.  MJX cannot run
these objects: its JAX backend raises ``NotImplementedError`` for flex
(the towel) and has no plugin code, so it would simulate the rope's cable
model without its bending and twisting elasticity (``mujoco.elasticity.cable``
is a C plugin).

**Demonstrations** (as :mod:`tpsn_jax.sim.erasing`): a kinesthetic
demonstration is simulated as a *teacher* policy (task specific: it pulls
with a force, the way a person pulls until the rope or towel is taut); its
gripper positions at 20 Hz are the demonstration's trajectory.  That
trajectory is then *replayed in the identical situation* with high servo
gains (:data:`REPLAY_SCALE` x the defaults: a taut rope or towel edge is so
stiff that the default gains' millimetre tracking errors would lose much of the
demonstrated force), and the recording keeps the observed gripper positions
and the forces from the joint torques.

**Transfer**: :func:`transfer` calls :func:`tpsn_jax.transfer_demos` once per
gripper (same clouds, so the same registrations and reference demo; DTW
aligns each gripper's warped positions, velocities and forces to the
reference demo's timeline; :func:`tpsn_jax.learn_impedance` learns each
gripper's ``3 x 3`` gains).

**Controllers** (the same two as the erasing task):

- kinematic baseline: the reference demo's warped trajectory tracked by the
  servos with the default gains, no force term;
- variable impedance (§2.5.4): the mean warped trajectory, servos at
  :data:`PD_FLOOR` (1 %) of the default gains, plus the joint force
  ``K_t (q_t - q) + K_v,t (qd_t - qd) + u_t`` (learned gains, mean warped
  force ``u_t``), recomputed every physics step from the observed state.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import numpy as np

CONTROL_DT = 0.05  # s: demonstrations and controllers at 20 Hz (as the erasing task)
SERVO_KP = 3000.0  # N/m: default position gain of each gripper joint
SERVO_KV = 150.0  # N s/m: default velocity gain
REPLAY_SCALE = 10.0  # demonstrations are replayed with 10x the default servo gains
PD_FLOOR = 0.01  # fraction of the default gains kept under the impedance controller (§2.5.4)
KP0 = 300.0  # N/m: prior translational gain K_p0 (the erasing task's prior)
KV0 = 30.0  # N s/m: prior K_v0
GRIPPER_MASS = 1.0  # kg
HANDS = ("l", "r")  # gripper 0 holds the left (-y) end or corner, gripper 1 the right (+y)


# ---- scene pieces ------------------------------------------------------------------------


def _vec(v):
    return " ".join(f"{float(a):.6g}" for a in v)


def grippers_mjcf(starts_23) -> str:
    """MJCF bodies of the two grippers (slide joints ``x, y, z``) at ``starts_23`` (m).

    The joints' zero is the start position, so ``qpos`` of gripper ``i`` is its
    displacement from ``starts_23[i]``.
    """
    starts = np.asarray(starts_23, float)
    out = []
    for name, p in zip(HANDS, starts):
        joints = "".join(f'<joint name="hand_{name}_{a}" type="slide" axis="{ax}" damping="0"/>'
                         for a, ax in zip("xyz", ("1 0 0", "0 1 0", "0 0 1")))
        out.append(f'    <body name="hand_{name}" pos="{_vec(p)}" gravcomp="1">{joints}'
                   f'<geom type="sphere" size="0.012" mass="{GRIPPER_MASS:g}" contype="0" '
                   f'conaffinity="0" rgba="0.2 0.2 0.2 1"/>'
                   f'<site name="tool_{name}" size="0.005"/></body>')
    return "\n".join(out)


def actuators_mjcf() -> str:
    """Position servos (default gains) on the six gripper joints."""
    return "\n".join(f'    <position name="servo_{n}_{a}" joint="hand_{n}_{a}" kp="{SERVO_KP:g}" '
                     f'kv="{SERVO_KV:g}"/>' for n in HANDS for a in "xyz")


def hand_dofs(m) -> np.ndarray:
    """``(2, 3)`` dof addresses of the gripper joints (also their qpos addresses)."""
    import mujoco

    ids = [[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"hand_{n}_{a}") for a in "xyz"]
           for n in HANDS]
    dofs = np.asarray([[m.jnt_dofadr[j] for j in row] for row in ids])
    if np.any(np.asarray(ids) < 0):  # pragma: no cover - scene generator changed
        raise RuntimeError("gripper joints not found in the model")
    return dofs


def set_servo_scale(m, scale):
    """Scales the six gripper servos' gains to ``scale`` x the defaults (in place on ``m``)."""
    m.actuator_gainprm[:6, 0] = SERVO_KP * scale
    m.actuator_biasprm[:6, 1] = -SERVO_KP * scale
    m.actuator_biasprm[:6, 2] = -SERVO_KV * scale


def equality_force(m, d, eq_id) -> np.ndarray:
    """``(3,)`` translational constraint force of equality ``eq_id`` (N; zero when inactive)."""
    import mujoco

    rows = (d.efc_type[:d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (d.efc_id[:d.nefc]
                                                                             == eq_id)
    f = d.efc_force[:d.nefc][rows]
    return f[:3] if f.size >= 3 else np.zeros(3)


# ---- controllers ------------------------------------------------------------------------


class Controller(NamedTuple):
    """Per-episode controller arrays (``W`` control steps at 20 Hz, 2 grippers).

    Attributes:
      q_ref: ``(W, 2, 3)`` desired gripper positions (m, world frame).
      kp: ``(W, 2, 3, 3)`` explicit stiffness on top of the servos (N/m).
      kv: ``(W, 2, 3, 3)`` explicit damping (N s/m).
      u_ff: ``(W, 2, 3)`` feed-forward force (N).
      servo_scale: scale of the default servo gains (1 baseline, 0.01 impedance floor).
    """

    q_ref: np.ndarray
    kp: np.ndarray
    kv: np.ndarray
    u_ff: np.ndarray
    servo_scale: float


def kinematic_controller(q_w23) -> Controller:
    """The baseline: track ``q_w23`` with the default servo gains, no force term."""
    q = np.asarray(q_w23, float)
    zeros = np.zeros(q.shape[:2] + (3, 3))
    return Controller(q, zeros, zeros, np.zeros_like(q), 1.0)


def impedance_controller(q_w23, kp_w233, kv_w233, u_w23) -> Controller:
    """The learned variable-impedance controller (servos at :data:`PD_FLOOR` of the defaults)."""
    return Controller(np.asarray(q_w23, float), np.asarray(kp_w233, float),
                      np.asarray(kv_w233, float), np.asarray(u_w23, float), PD_FLOOR)


def controller_policy(ctrl: Controller, starts_23, steps_per_waypoint) -> Callable:
    """The per-physics-step policy of a :class:`Controller` (servo targets + joint force).

    Desired positions are linearly interpolated between waypoints; the desired
    velocity is the waypoint difference.  The servo target carries the
    velocity feed-forward ``q + (kv / kp) qd`` (as in the erasing task), and the
    explicit force uses the observed positions and velocities of this step.
    """
    q_ref = np.asarray(ctrl.q_ref, float)
    n_way = q_ref.shape[0]
    qd_ref = np.concatenate([np.diff(q_ref, axis=0), np.zeros((1, 2, 3))]) / CONTROL_DT
    starts = np.asarray(starts_23, float)
    lead = SERVO_KV / SERVO_KP  # kv / kp of the servos, whatever their common scale
    explicit = bool(np.any(ctrl.kp) or np.any(ctrl.kv) or np.any(ctrl.u_ff))

    def policy(k, q_obs, qd_obs, m=None, d=None):
        w = min(k // steps_per_waypoint, n_way - 1)
        frac = (k % steps_per_waypoint) / steps_per_waypoint
        nxt = min(w + 1, n_way - 1)
        q_des = q_ref[w] + frac * (q_ref[nxt] - q_ref[w])
        qd_des = qd_ref[w]
        servo = q_des + lead * qd_des - starts
        if not explicit:
            return servo, np.zeros((2, 3))
        force = (np.einsum("hij,hj->hi", ctrl.kp[w], q_des - q_obs)
                 + np.einsum("hij,hj->hi", ctrl.kv[w], qd_des - qd_obs) + ctrl.u_ff[w])
        return servo, force
    return policy


class Record(NamedTuple):
    """What :func:`simulate` records at the start of every control step.

    Attributes:
      hand_pos: ``(W, 2, 3)`` observed gripper positions (m).
      hand_force: ``(W, 2, 3)`` gripper force from the joint torques (actuator + applied), N.
      probe: dict of task arrays with a leading ``W`` axis (from the probe callable).
      finite: whether the state stayed finite.
    """

    hand_pos: np.ndarray
    hand_force: np.ndarray
    probe: dict
    finite: bool


def simulate(m, d, policy, n_waypoints, steps_per_waypoint, starts_23,
             probe: Optional[Callable] = None, events: Optional[Callable] = None) -> Record:
    """Runs ``n_waypoints * steps_per_waypoint`` C MuJoCo steps under ``policy``.

    Args:
      m, d: ``mujoco.MjModel`` / ``mujoco.MjData`` (``d`` is advanced in place;
        pass a copy to keep the start state).
      policy: ``policy(k, q_obs (2, 3), qd_obs (2, 3), m, d) -> (servo_target (2, 3),
        joint_force (2, 3))``; ``servo_target`` is relative to ``starts_23``.
      n_waypoints, steps_per_waypoint: episode length.
      starts_23: gripper start positions (the joints' zero), m.
      probe: ``probe(m, d) -> dict`` of arrays recorded every control step.
      events: ``events(k, m, d)`` called before each step (e.g. to release a grasp).

    Returns:
      :class:`Record`.
    """
    import mujoco

    dofs = hand_dofs(m)
    starts = np.asarray(starts_23, float)
    n_steps = n_waypoints * steps_per_waypoint
    pos = np.zeros((n_waypoints, 2, 3))
    frc = np.zeros((n_waypoints, 2, 3))
    probes = []
    finite = True
    for k in range(n_steps):
        q_obs = d.qpos[dofs] + starts
        qd_obs = d.qvel[dofs]
        if k % steps_per_waypoint == 0:
            w = k // steps_per_waypoint
            pos[w] = q_obs
            frc[w] = d.actuator_force[:6].reshape(2, 3) + d.qfrc_applied[dofs]
            if probe is not None:
                probes.append(probe(m, d))
        if events is not None:
            events(k, m, d)
        servo, force = policy(k, q_obs, qd_obs, m, d)
        d.ctrl[:6] = np.asarray(servo).reshape(6)
        d.qfrc_applied[dofs.ravel()] = np.asarray(force).reshape(6)
        mujoco.mj_step(m, d)
        if not np.all(np.isfinite(d.qpos)):
            finite = False
            break
    if not finite:
        pos[w:] = np.nan
        frc[w:] = np.nan
        while probes and len(probes) < n_waypoints:
            probes.append(_nan_like(probes[-1]))
    probe_out = ({key: np.stack([p[key] for p in probes]) for key in probes[0]}
                 if probes else {})
    return Record(pos, frc, probe_out, finite)


def _nan_like(sample: dict) -> dict:
    """A probe sample of NaNs shaped like ``sample`` (for episodes that blew up)."""
    return {k: np.full(np.shape(v), np.nan) for k, v in sample.items()}


# ---- demonstrations and transfer ------------------------------------------------------


class Demonstrations(NamedTuple):
    """Recorded demonstrations of a two-gripper task (``K`` demos, ``W`` control steps).

    Attributes:
      specs: the task's per-demo variation records.
      teacher: ``(K, W, 2, 3)`` the teacher's gripper positions (the kinesthetic demo).
      positions: ``(K, W, 2, 3)`` observed gripper positions of the high-gain replay.
      forces: ``(K, W, 2, 3)`` gripper forces from the replay's joint torques (N).
      clouds: ``(K, n, 3)`` scene points at the start of each demo (m).
      probe: dict of task arrays ``(K, W, ...)`` from the replays.
      finite: ``(K,)``.
    """

    specs: tuple
    teacher: np.ndarray
    positions: np.ndarray
    forces: np.ndarray
    clouds: np.ndarray
    probe: dict
    finite: np.ndarray


def _poses(pos_tw3):
    poses = np.tile(np.eye(4, dtype=np.float32), pos_tw3.shape[:-1] + (1, 1))
    poses[..., :3, 3] = pos_tw3
    return poses


class Transfer(NamedTuple):
    """Both grippers transferred to a test scene (``W`` control steps).

    Attributes:
      reference: index of the reference demo (lowest registration cost).
      registration_cost: ``(K,)``.
      baseline: ``(W, 2, 3)`` the reference demo's warped positions (kinematic baseline).
      mean: ``(W, 2, 3)`` mean warped, time-aligned positions.
      kp, kv: ``(W, 2, 3, 3)`` learned gains (N/m, N s/m).
      u_ff: ``(W, 2, 3)`` mean warped force (N).
      aligned_pos, aligned_force: ``(K, W, 2, 3)`` every demo's warped positions (m) and
        forces (N) on the reference timeline (what the gains are learned from).
    """

    reference: int
    registration_cost: np.ndarray
    baseline: np.ndarray
    mean: np.ndarray
    kp: np.ndarray
    kv: np.ndarray
    u_ff: np.ndarray
    aligned_pos: np.ndarray
    aligned_force: np.ndarray


def transfer(demos: Demonstrations, test_cloud, sigma=1.0) -> Transfer:
    """Transfers both grippers' demonstrations to a test cloud (:func:`tpsn_jax.transfer_demos`).

    One ``transfer_demos`` call per gripper on the same clouds (bidirectional
    TPS-RPM with the library defaults, warped positions and forces, DTW to the
    lowest-cost demo, :func:`tpsn_jax.learn_impedance` with priors
    :data:`KP0`, :data:`KV0` and window ``sigma`` seconds).

    Args:
      demos: :class:`Demonstrations`.
      test_cloud: ``(m, 3)`` test scene points (m).
      sigma: temporal window of the impedance estimate (s; the seed: 1 s).

    Returns:
      :class:`Transfer`.
    """
    import tpsn_jax as tj

    cloud = np.asarray(test_cloud, np.float32)
    if cloud.ndim != 2 or cloud.shape[-1] != 3 or not np.all(np.isfinite(cloud)):
        raise ValueError(f"test_cloud must be a finite (m, 3) array, got shape {cloud.shape}")
    eye = np.eye(3, dtype=np.float32)
    out = []
    for h in range(2):
        res = tj.transfer_demos(demos.clouds.astype(np.float32),
                                _poses(demos.positions[:, :, h].astype(np.float32)),
                                demos.forces[:, :, h].astype(np.float32), cloud, dt=CONTROL_DT,
                                kp0=KP0 * eye, kv0=KV0 * eye, sigma=sigma)
        out.append(res)
    refs = [int(r.reference) for r in out]
    if refs[0] != refs[1]:  # pragma: no cover - the two calls register the same clouds
        raise RuntimeError(f"the two grippers' transfers chose different reference demos {refs}")
    ref = refs[0]
    stack = lambda f, axis=1: np.stack([np.asarray(f(r), float) for r in out], axis=axis)
    return Transfer(ref, np.asarray(out[0].registration_cost, float),
                    stack(lambda r: r.warped_poses[ref][:, :3, 3]),
                    stack(lambda r: r.mean_poses[:, :3, 3]), stack(lambda r: r.impedance.kp),
                    stack(lambda r: r.impedance.kv), stack(lambda r: r.mean_forces),
                    stack(lambda r: r.aligned_poses[:, :, :3, 3], 2),
                    stack(lambda r: r.aligned_forces, 2))


def prior_ablation(tr: Transfer, segment, w_ps=(0.1, 0.01, 0.001, 0.0), sigmas=(1.0, 0.25)):
    """Learned side-to-side gain ``K_p,yy`` over ``segment`` for other prior weights and windows.

    Re-learns the gains of both grippers with :func:`tpsn_jax.learn_impedance`
    from the same aligned demonstrations (``tr.aligned_pos``,
    ``tr.aligned_force``), the prior gains :data:`KP0`, :data:`KV0` and the
    seed's ``w_v = 10``, for each prior weight ``w_p`` (the seed: 0.1) and window
    ``sigma`` (the seed: 1 s).

    Returns:
      list of dicts ``{w_p, sigma, kyy: [left, right]}`` (N/m, medians over ``segment`` s).
    """
    import tpsn_jax as tj

    eye = np.eye(3, dtype=np.float32)
    rows = []
    for sigma in sigmas:
        for w_p in w_ps:
            kyy = []
            for h in range(2):
                res = tj.learn_impedance(tr.aligned_pos[:, :, h].astype(np.float32),
                                         tr.aligned_force[:, :, h].astype(np.float32),
                                         dt=CONTROL_DT, sigma=sigma, kp0=KP0 * eye,
                                         kv0=KV0 * eye, w_p=w_p)
                kyy.append(segment_median(np.asarray(res.kp)[:, 1, 1], *segment))
            rows.append(dict(w_p=w_p, sigma=sigma, kyy=kyy))
    return rows


def segment_median(values_w, start_s, end_s):
    """Median of ``values_w`` (a 20 Hz series) over ``[start_s, end_s)`` seconds."""
    v = np.asarray(values_w)
    i0, i1 = int(round(start_s / CONTROL_DT)), int(round(end_s / CONTROL_DT))
    return float(np.median(v[i0:max(i1, i0 + 1)]))


def plot_gains(kp_w233, path, title, segments=(), force_w23=None):
    """The learned position gains over time, both grippers (the seed's Fig. 2.5 style).

    Args:
      kp_w233: ``(W, 2, 3, 3)`` learned gains (N/m).
      path: output PNG.
      title: figure title.
      segments: ``[(start_s, end_s, label), ...]`` shaded spans.
      force_w23: optional ``(W, 2, 3)`` mean feed-forward force drawn in a panel above.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    kp = np.asarray(kp_w233)
    t = np.arange(kp.shape[0]) * CONTROL_DT
    rows = 2 if force_w23 is not None else 1
    fig, axes = plt.subplots(rows, 2, figsize=(10, 3.2 * rows), sharex=True, squeeze=False)
    names = ("x (forward)", "y (side to side)", "z (up)")
    colors = ("tab:green", "tab:red", "tab:blue")
    for h, label in enumerate(("left gripper", "right gripper")):
        ax = axes[-1, h]
        for i in range(3):
            ax.plot(t, kp[:, h, i, i], color=colors[i], lw=1.6, label=f"K_p {names[i]}")
        for s0, s1, name in segments:
            for a in axes[:, h]:
                a.axvspan(s0, s1, color="0.85", zorder=0)
            ax.text(0.5 * (s0 + s1), ax.get_ylim()[1] * 0.0, name, ha="center", va="bottom",
                    fontsize=8)
        ax.axhline(KP0, color="k", ls=":", lw=0.8, label=f"prior {KP0:g} N/m")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("position gain (N/m)")
        ax.set_title(label, fontsize=9)
        if force_w23 is not None:
            af = axes[0, h]
            for i in range(3):
                af.plot(t, np.asarray(force_w23)[:, h, i], color=colors[i], lw=1.2,
                        label=f"u {names[i]}")
            af.set_ylabel("feed-forward force (N)")
            af.axhline(0.0, color="k", lw=0.5)
    axes[-1, 0].legend(fontsize=7, loc="upper right")
    if force_w23 is not None:
        axes[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)



def gain_diagnostics(tr: Transfer, segment, w_ps=(0.1, 0.0)) -> dict:
    """What the side-to-side gain ``K_p,yy`` over ``segment`` is made of (both grippers).

    From the same aligned demonstrations: the spread of the demos' positions
    (m) and forces (N) per axis (standard deviation over the demos, median over
    the segment), the correlation of the side-to-side position and force across
    the demos, and ``K_p,yy`` (medians over the segment) of three fits for each
    prior weight ``w_p``: the seed's ``3 x 3`` law with the PSD clip, the same
    without the clip (``clip="none"``), and a separate 1-D law per axis.

    Returns:
      dict of lists (one entry per gripper) and ``kyy`` rows ``{fit, w_p, kyy}``.
    """
    import tpsn_jax as tj

    i0, i1 = int(round(segment[0] / CONTROL_DT)), int(round(segment[1] / CONTROL_DT))
    pos = tr.aligned_pos[:, i0:i1]
    frc = tr.aligned_force[:, i0:i1]
    out = dict(position_spread_m=np.median(pos.std(axis=0), axis=0).round(5).tolist(),
               force_spread_n=np.median(frc.std(axis=0), axis=0).round(3).tolist())
    corr = []
    for h in range(2):
        q, u = pos[:, :, h, 1], frc[:, :, h, 1]
        qc, uc = q - q.mean(0), u - u.mean(0)
        den = np.sqrt((qc ** 2).sum(0) * (uc ** 2).sum(0))
        corr.append(float(np.median(np.where(den > 0, (qc * uc).sum(0) / np.where(den > 0, den, 1),
                                              0.0))))
    out["yy_position_force_correlation"] = corr
    eye3, eye1 = np.eye(3, dtype=np.float32), np.eye(1, dtype=np.float32)
    rows = []
    for w_p in w_ps:
        for fit in ("3x3 psd", "3x3 unclipped", "per axis"):
            kyy = []
            for h in range(2):
                q = tr.aligned_pos[:, :, h].astype(np.float32)
                u = tr.aligned_force[:, :, h].astype(np.float32)
                if fit == "per axis":
                    res = tj.learn_impedance(q[..., 1:2], u[..., 1:2], dt=CONTROL_DT, sigma=1.0,
                                             kp0=KP0 * eye1, kv0=KV0 * eye1, w_p=w_p)
                    k = np.asarray(res.kp)[:, 0, 0]
                else:
                    res = tj.learn_impedance(q, u, dt=CONTROL_DT, sigma=1.0, kp0=KP0 * eye3,
                                             kv0=KV0 * eye3, w_p=w_p,
                                             clip="psd" if fit == "3x3 psd" else "none")
                    k = np.asarray(res.kp)[:, 1, 1]
                kyy.append(segment_median(k, *segment))
            rows.append(dict(fit=fit, w_p=w_p, kyy=kyy))
    out["kyy"] = rows
    return out


def diagnostics_lines(diag, segment_name) -> list:
    """Markdown lines of a :func:`gain_diagnostics` dict."""
    if not diag:
        return []
    ps = np.asarray(diag["position_spread_m"]) * 1000
    fs = np.asarray(diag["force_spread_n"])
    lines = ["", f"While {segment_name}, the demonstrations' spread (std over the 5 demos) of the "
             f"positions x, y, z: left {ps[0, 0]:.1f}, {ps[0, 1]:.1f}, {ps[0, 2]:.1f} mm, right "
             f"{ps[1, 0]:.1f}, {ps[1, 1]:.1f}, {ps[1, 2]:.1f} mm; of the forces: left "
             f"{fs[0, 0]:.2f}, {fs[0, 1]:.2f}, {fs[0, 2]:.2f} N, right {fs[1, 0]:.2f}, "
             f"{fs[1, 1]:.2f}, {fs[1, 2]:.2f} N; side-to-side position-force correlation "
             f"{diag['yy_position_force_correlation'][0]:+.2f} / "
             f"{diag['yy_position_force_correlation'][1]:+.2f}.  K_p,yy (left / right) by fit:",
             "", "| fit | " + " | ".join(f"w_p = {w:g}" for w in
                                        sorted({r['w_p'] for r in diag['kyy']}, reverse=True))
             + " |", "|---|" + "---|" * len({r["w_p"] for r in diag["kyy"]})]
    for fit in ("3x3 psd", "3x3 unclipped", "per axis"):
        sel = sorted((r for r in diag["kyy"] if r["fit"] == fit), key=lambda r: -r["w_p"])
        lines.append(f"| {fit} | " + " | ".join(f"{r['kyy'][0]:.0f} / {r['kyy'][1]:.0f}"
                                                 for r in sel) + " |")
    return lines

def ablation_lines(profile, key, segment_name):
    """Markdown lines of a :func:`prior_ablation` table stored in ``profile[key]``."""
    rows = profile.get(key)
    if not rows:
        return []
    out = ["", f"Why (same aligned demonstrations, scene of the gain figure): K_p,yy while "
           f"{segment_name}, left / right, re-learned with other prior weights w_p and windows "
           "sigma (the seed: w_p = 0.1, sigma = 1 s):", "",
           "| sigma (s) | " + " | ".join(f"w_p = {w:g}" for w in sorted({r['w_p'] for r in rows},
                                                                         reverse=True)) + " |",
           "|---|" + "---|" * len({r['w_p'] for r in rows})]
    for sigma in sorted({r["sigma"] for r in rows}, reverse=True):
        sel = sorted((r for r in rows if r["sigma"] == sigma), key=lambda r: -r["w_p"])
        out.append(f"| {sigma:g} | " + " | ".join(f"{r['kyy'][0]:.0f} / {r['kyy'][1]:.0f}"
                                                  for r in sel) + " |")
    return out


def write_text(path, text: str):
    """Writes ``text`` atomically (a temporary file in the same folder, then a rename)."""
    import os
    import tempfile

    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would differ from every other output
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_json(path, obj):
    """Writes ``obj`` as indented JSON, atomically."""
    import json

    write_text(path, json.dumps(obj, indent=1) + "\n")
