r"""The whiteboard-erasing experiment (seed 001 §2.6): transfer, both controllers, the table.

* :func:`transfer` — registers the demo board onto a test board
  (:func:`tpsn_jax.transfer_demos`: bidirectional TPS-RPM per demo, warped
  poses and forces, DTW to the lowest-cost demo, the learned variable
  impedance);
* :func:`compare` — IK for both controllers' trajectories
  (:mod:`tpsn_jax.sim.erasing_control`) and every episode of both in one
  MJX batch (:mod:`tpsn_jax.sim.erasing_rollout`);
* :func:`run_experiment` — records the demonstrations
  (:mod:`tpsn_jax.sim.erasing_demos`), runs the mode's test scenes (the
  eraser held higher in the gripper, the board raised or lowered) and writes
  ``erasing.md``, ``erasing.json`` and ``erasing.png``.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import numpy as np

from tpsn_jax.sim import erasing_control as control
from tpsn_jax.sim import erasing_demos as demos_mod
from tpsn_jax.sim import erasing_rollout as rollout
from tpsn_jax.sim import erasing_scene as scene
from tpsn_jax.sim import insertion
from tpsn_jax.sim.erasing_rollout import FORCE_THRESHOLD

KP0 = 300.0  # N/m: prior translational gain K_p0 (a modest Cartesian stiffness)
KV0 = 30.0  # N s/m


class Scene(NamedTuple):
    """A test variation: the eraser ``grasp_height`` higher (m), the board moved by ``board_offset``."""

    grasp_height: float
    board_offset: tuple


def transfer(demos: demos_mod.Demonstrations, board_offset):
    """Transfers the demos to a test board (:func:`tpsn_jax.transfer_demos`).

    Args:
      demos: :class:`~tpsn_jax.sim.erasing_demos.Demonstrations`.
      board_offset: ``(3,)`` board displacement of the test scene (m).

    Returns:
      ``(result, baseline_poses)``: the :class:`~tpsn_jax.TransferResult`
      (mean trajectory, mean force/torque, learned gains) and ``(W, 4, 4)``
      the reference demo's warped poses (the kinematic baseline's trajectory).
    """
    import tpsn_jax as tj

    eye = np.eye(3, dtype=np.float32)
    res = tj.transfer_demos(demos.clouds, demos.poses, demos.forces,
                            scene.board_cloud(board_offset).astype(np.float32),
                            dt=scene.CONTROL_DT,
                            kp0=KP0 * eye, kv0=KV0 * eye, demo_torques=demos.torques,
                            demo_lengths=demos.lengths, sigma=1.0)
    ref = int(res.reference)
    return res, np.asarray(res.warped_poses[ref])


class Comparison(NamedTuple):
    """Both controllers on a batch of test scenes (``E = 2 x scenes`` episodes).

    Attributes:
      scenes: the :class:`Scene` of each episode.
      controller: ``(E,)`` ``"kinematic"`` or ``"impedance"``.
      erased: ``(E,)`` final erased fraction; erased_t: ``(E, S)`` over time.
      force: ``(E, S)`` normal force (N).
      finite: ``(E,)``.
      ik_error: ``(E,)`` worst IK position error (m).
      gains: ``(scenes, W, 3, 3)`` learned position gains per scene (N/m).
      mean_force: ``(scenes, W, 3)`` feed-forward force per scene (N).
      reference_length: ``(scenes,)`` length of the reference demo's timeline.
      eraser_pos: ``(E, S, 3)`` eraser centre every physics step (m).
      tilt: ``(E, S)`` angle of the eraser's face normal to the vertical (rad).
      qpos: ``(E, W, 7)`` observed joints at every control step (rad).
    """

    scenes: tuple
    controller: tuple
    erased: np.ndarray
    erased_t: np.ndarray
    force: np.ndarray
    finite: np.ndarray
    ik_error: np.ndarray
    gains: np.ndarray
    mean_force: np.ndarray
    reference_length: np.ndarray
    eraser_pos: np.ndarray
    tilt: np.ndarray
    qpos: np.ndarray


def compare(demos: demos_mod.Demonstrations, scenes, bucket: Optional[int] = None,
            rot_gains=(control.ROT_KP, control.ROT_KV),
            model: Optional[insertion.SceneModel] = None) -> Comparison:
    """Runs the kinematic baseline and the impedance controller on every test scene.

    Registration/transfer runs once per scene; IK and physics of all
    ``2 x len(scenes)`` episodes run as one batch each (padded to ``bucket``).

    Args:
      demos: :class:`~tpsn_jax.sim.erasing_demos.Demonstrations`.
      scenes: sequence of :class:`Scene`.
      bucket: compiled batch size (default: the larger of ``2 * len(scenes)``
        and the number of demos, so a small comparison reuses the demo
        recording's compiled programs).
      rot_gains: the impedance controller's orientation stiffness and damping.
      model: the scene (default :func:`tpsn_jax.sim.erasing_scene.build_model`).

    Returns:
      :class:`Comparison`.
    """
    checked = []
    for i, s in enumerate(scenes):
        height, offset = float(s[0]), np.asarray(s[1], float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise ValueError(f"scenes[{i}].board_offset must be 3 finite numbers (m), got {s[1]!r}")
        if not (np.isfinite(height) and abs(height) <= 0.1):
            raise ValueError(f"scenes[{i}].grasp_height must be finite and within 0.1 m, "
                             f"got {height!r}")
        checked.append(Scene(height, tuple(float(a) for a in offset)))
    scenes = tuple(checked)
    if not scenes:
        raise ValueError("scenes must not be empty")
    model = scene.build_model() if model is None else model
    n_ep = 2 * len(scenes)
    bucket = max(n_ep, len(demos.specs)) if bucket is None else bucket
    results = [transfer(demos, s.board_offset) for s in scenes]
    poses = np.stack([p for _, base in results for p in (base, np.asarray(_.mean_poses))])
    planned = control.plan_jit(model.chain, rollout.pad_batch(poses.astype(np.float32), bucket))
    q, jac, perr = (np.asarray(a)[:n_ep] for a in planned)
    ctrls = []
    for i, (res, _) in enumerate(results):
        imp = res.impedance
        ctrls.append(control.kinematic_controller(q[2 * i]))
        ctrls.append(control.impedance_controller(q[2 * i + 1], jac[2 * i + 1], imp.kp, imp.kv,
                                                  res.mean_forces, res.mean_torques,
                                                  *rot_gains))
    ctrl = control.stack(ctrls)
    grasp = np.repeat([s.grasp_height for s in scenes], 2).astype(np.float32)
    board = np.repeat([s.board_offset for s in scenes], 2, axis=0).astype(np.float32)
    rec = rollout.rollout_program(model.mjx)(*rollout.pad_batch((ctrl, grasp, board), bucket))
    mk = rollout.pad_batch((scene.marks()[None] + board[:, None]).astype(np.float32), bucket)
    erased_t, _ = rollout.metrics_jit(rec, mk)
    erased_t = np.asarray(erased_t)[:n_ep]
    rec = jax.tree.map(lambda a: np.asarray(a)[:n_ep], rec)
    return Comparison(tuple(s for s in scenes for _ in range(2)),
                      ("kinematic", "impedance") * len(scenes), erased_t[:, -1], erased_t,
                      rec.force, rec.finite, perr.max(axis=1),
                      np.stack([np.asarray(r.impedance.kp) for r, _ in results]),
                      np.stack([np.asarray(r.mean_forces) for r, _ in results]),
                      np.array([demos.lengths[int(r.reference)] for r, _ in results]),
                      rec.eraser_pos,
                      np.arccos(np.clip(-rec.eraser_rot[:, :, 2, 0], -1.0, 1.0)), rec.qpos)


GRASP_HEIGHTS = {"full": (0.0, 0.01, 0.02, 0.03, 0.04, 0.05), "quick": (0.0, 0.02, 0.035, 0.05)}
BOARD_HEIGHTS = {"full": (-0.01, 0.0, 0.01, 0.02), "quick": (0.0, 0.015)}
EXPERIMENT_SCENES = {
    mode: tuple(Scene(h, (0.0, 0.0, z)) for z in BOARD_HEIGHTS[mode] for h in GRASP_HEIGHTS[mode])
    for mode in ("full", "quick")}
EXPERIMENT_SCENES["toy"] = (Scene(0.03, (0.0, 0.0, 0.0)), Scene(0.04, (0.0, 0.0, 0.01)))
TOY_BUCKET = 5  # the toy run shares its compiled programs with the tests (5 demos)


def _summary(comp: Comparison, demos: demos_mod.Demonstrations) -> dict:
    rows = []
    for i, (sc, name) in enumerate(zip(comp.scenes, comp.controller)):
        f = comp.force[i]
        contact = f > FORCE_THRESHOLD
        rows.append(dict(controller=name, grasp_height_m=sc.grasp_height,
                         board_offset_m=list(sc.board_offset),
                         erased_fraction=float(comp.erased[i]),
                         pressing_time_s=float(contact.sum() * scene.DT),
                         mean_pressing_force_n=float(f[contact].mean()) if contact.any() else 0.0,
                         max_force_n=float(f.max()), finite=bool(comp.finite[i]),
                         ik_error_m=float(comp.ik_error[i])))
    demo_rows = [dict(shift_m=list(s.shift), speed=s.speed, depth_m=s.depth,
                      erased_fraction=float(demos.erased[k, -1]),
                      mean_pressing_force_n=float(demos.force[k][demos.force[k] > FORCE_THRESHOLD]
                                                  .mean()))
                 for k, s in enumerate(demos.specs)]
    wipe = [slice(n // 3, 2 * n // 3) for n in comp.reference_length]
    kzz = np.array([np.median(g[w, 2, 2]) for g, w in zip(comp.gains, wipe)])
    eig = np.array([np.median(np.linalg.eigvalsh(0.5 * (g[w] + np.swapaxes(g[w], -1, -2))),
                              axis=0) for g, w in zip(comp.gains, wipe)])
    ffz = np.array([np.median(f[w, 2]) for f, w in zip(comp.mean_force, wipe)])
    gains = dict(kp_zz_wiping_n_per_m=kzz.tolist(), kp_eigenvalues_wiping_n_per_m=eig.tolist(),
                 feed_forward_z_wiping_n=ffz.tolist())
    return dict(episodes=rows, demos=demo_rows, learned=gains)


def table_markdown(summary: dict) -> str:
    """Per grasp height (over the board heights): erased fraction and pressing force per controller."""
    rows = summary["episodes"]
    heights = sorted({r["grasp_height_m"] for r in rows})
    lines = ["| eraser held higher by | board heights | kinematic: erased (mean, min) | "
             "kinematic: force (N) | impedance: erased (mean, min) | impedance: force (N) |",
             "|---|---|---|---|---|---|"]
    for h in heights:
        cells = []
        boards = sorted({r["board_offset_m"][2] for r in rows if r["grasp_height_m"] == h})
        for name in ("kinematic", "impedance"):
            sel = [r for r in rows if r["grasp_height_m"] == h and r["controller"] == name]
            er = np.array([r["erased_fraction"] for r in sel])
            fo = np.array([r["mean_pressing_force_n"] for r in sel])
            cells += [f"{er.mean():.2f} ({er.min():.2f})", f"{fo.mean():.1f}"]
        bz = ", ".join(f"{b * 100:+.1f}" for b in boards)
        lines.append(f"| {h * 100:.1f} cm | {bz} cm | " + " | ".join(cells) + " |")
    demos = summary["demos"]
    erased = ", ".join(f"{d['erased_fraction']:.2f}" for d in demos)
    forces = ", ".join(f"{d['mean_pressing_force_n']:.1f}" for d in demos)
    lines.append("")
    lines.append(f"Demonstrations replayed in their own scene: erased {erased}; pressing force "
                 f"{forces} N. Erasing needs a normal force above {FORCE_THRESHOLD:g} N under "
                 f"the eraser.")
    learned = summary.get("learned")
    if learned:
        def span(values, fmt="{:.0f}"):
            lo, hi = (fmt.format(float(v) + 0.0) for v in (np.min(values), np.max(values)))
            return lo if lo == hi else f"{lo} to {hi}"

        eig = np.round(np.asarray(learned["kp_eigenvalues_wiping_n_per_m"]), 1) + 0.0
        lines.append("")
        lines.append(f"Learned while wiping (middle third of the reference timeline, median over "
                     f"time; range over the scenes): K_p eigenvalues "
                     f"{', '.join(span(eig[:, i]) for i in range(3))} N/m (prior {KP0:g} N/m); "
                     f"vertical K_p,zz {span(learned['kp_zz_wiping_n_per_m'])} N/m; feed-forward "
                     f"force u_z {span(learned['feed_forward_z_wiping_n'], '{:.1f}')} N.")
    return "\n".join(lines)


def plot(comp: Comparison, demos: demos_mod.Demonstrations, path):
    """Force and erased fraction over time for both controllers (the eraser held >= 2 cm higher)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    t = np.arange(comp.force.shape[1]) * scene.DT
    fig, (ax_f, ax_e) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True)
    for k in range(len(demos.specs)):
        ax_f.plot(t[:demos.force.shape[1]], demos.force[k], color="0.75", lw=0.8,
                  label="demos (own scene)" if k == 0 else None)
    higher = np.array([s.grasp_height >= 0.02 - 1e-9 for s in comp.scenes])
    if not higher.any():
        higher[:] = True
    for name, color in (("kinematic", "tab:red"), ("impedance", "tab:blue")):
        sel = higher & (np.array(comp.controller) == name)
        for ax, data in ((ax_f, comp.force[sel]), (ax_e, comp.erased_t[sel])):
            ax.plot(t, data.mean(axis=0), color=color, lw=1.8,
                    label=f"{name} (mean of {sel.sum()})")
            ax.fill_between(t, data.min(axis=0), data.max(axis=0), color=color, alpha=0.2)
    ax_f.axhline(FORCE_THRESHOLD, color="k", ls=":", lw=0.8, label="erasing threshold")
    ax_f.set_ylabel("eraser-board normal force (N)")
    ax_e.set_ylabel("fraction of the path erased")
    ax_e.set_xlabel("time (s)")
    ax_f.legend(fontsize=8, loc="upper right")
    ax_e.legend(fontsize=8, loc="upper left")
    ax_f.set_title("Erasing with the eraser held 2-5 cm higher than in the demos (band: min-max)",
                   fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)


def run_experiment(mode: str, out: str, progress=print,
                   model: Optional[insertion.SceneModel] = None) -> dict:
    """Records the demos, runs both controllers on the mode's test scenes, writes the outputs.

    Args:
      mode: ``"full"`` (6 grasp heights x 4 board heights), ``"quick"`` (4 x 2)
        or ``"toy"`` (2 scenes, test size).
      out: output folder; ``erasing.md``, ``erasing.json`` and ``erasing.png``
        are written there.
      progress: a callable taking status lines.
      model: the scene (default :func:`tpsn_jax.sim.erasing_scene.build_model`).

    Returns:
      The summary dict (also in ``erasing.json``).
    """
    import json
    import os
    import platform
    import time

    if mode not in EXPERIMENT_SCENES:
        raise ValueError(f"mode must be one of {tuple(EXPERIMENT_SCENES)}, got {mode!r}")
    scenes = EXPERIMENT_SCENES[mode]
    model = scene.build_model() if model is None else model
    bucket = TOY_BUCKET if mode == "toy" else max(2 * len(scenes), len(demos_mod.DEMO_SPECS))
    os.makedirs(out, exist_ok=True)
    t0 = time.perf_counter()
    progress(f"recording {len(demos_mod.DEMO_SPECS)} demonstrations (MJX replays, batch {bucket})")
    demos = demos_mod.record_demonstrations(bucket=bucket, model=model)
    t1 = time.perf_counter()
    progress(f"transfer + both controllers on {len(scenes)} test scenes ({2 * len(scenes)} "
             f"episodes, batch {bucket})")
    comp = compare(demos, scenes, bucket=bucket, model=model)
    t2 = time.perf_counter()
    summary = _summary(comp, demos)
    summary["meta"] = dict(mode=mode, scenes=len(scenes), episodes=2 * len(scenes),
                           physics_steps=demos_mod.N_WAYPOINTS * scene.STEPS_PER_WAYPOINT,
                           dt_s=scene.DT,
                           force_threshold_n=FORCE_THRESHOLD, kp0_n_per_m=KP0, kv0_ns_per_m=KV0,
                           pd_floor=control.PD_FLOOR, demos_s=round(t1 - t0, 2),
                           test_s=round(t2 - t1, 2), device=jax.devices()[0].device_kind,
                           machine=platform.processor() or platform.machine(),
                           cpu_count=os.cpu_count())
    with open(os.path.join(out, "erasing.json"), "w") as fh:
        json.dump(summary, fh, indent=1)
    table = table_markdown(summary)
    with open(os.path.join(out, "erasing.md"), "w") as fh:
        fh.write(f"# Whiteboard erasing, eraser held higher ({mode}: {len(scenes)} scenes x 2 "
                 f"controllers, MJX)\n\n{table}\n")
    plot(comp, demos, os.path.join(out, "erasing.png"))
    return summary
