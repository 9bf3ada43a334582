# Cells for notebooks/03_multi_demo.ipynb: "Force-based manipulation: erasing with the eraser
# held higher".  Each "# %%" block is one cell ("[markdown]" blocks are markdown cells).  Toy size:
# 5 recorded demos and 2 test scenes x 2 controllers, one batched MJX program (about a minute
# of compilation on 2 CPU cores, seconds to run).

# %% [markdown]
# ## Force-based manipulation: erasing a whiteboard with the eraser held higher
#
# The PR2 arm holds an eraser (welded in the gripper) above a whiteboard with a line of marks.
# Five demonstrations wipe the line with different start offsets, speeds and pressing depths;
# each is *recorded* by replaying it in MJX with high gains and reading the joint torques, so
# a demonstration is a kinematic trajectory plus the end-effector force
# $u = (J J^\top)^{-1} J \tau$.
#
# At test time the eraser sits 3-4 cm higher in the gripper (and the board may be raised).
# `tpsn_jax.transfer_demos` registers the demo board onto the test board, warps poses and
# forces, aligns the demos with DTW and learns time-varying gains $K_{p,t}, K_{v,t}$
# (`learn_impedance`). Two controllers run side by side, batched with `vmap`:
#
# * **kinematic**: the warped demo tracked with the default PD gains;
# * **impedance**: the mean warped trajectory with $K^\theta_t = J_t^\top K_{p,t} J_t + K_{pd}$
#   ($K_{pd}$ = 1 % of the default gains) and the feed-forward force $J_t^\top \bar u_t$.
#
# A mark counts as erased once the eraser covers it while pressing with more than 3 N.

# %%
import numpy as np
import matplotlib.pyplot as plt
from tpsn_jax.sim import erasing

demos = erasing.record_demonstrations()          # 5 MJX replays of the demonstrations
print("demo replays, erased fraction:", demos.erased[:, -1])
print("pressing depth (mm):", [1e3 * s.depth for s in demos.specs])

scenes = [erasing.Scene(0.03, (0.0, 0.0, 0.0)),   # eraser 3 cm higher
          erasing.Scene(0.04, (0.0, 0.0, 0.01))]  # 4 cm higher, board 1 cm higher
comp = erasing.compare(demos, scenes)  # transfer, IK, both controllers: one batch of 5 (as the demos)
for scene, name, erased in zip(comp.scenes, comp.controller, comp.erased):
    print(f"held {100 * scene.grasp_height:.0f} cm higher, board {100 * scene.board_offset[2]:+.0f} cm:"
          f" {name:9s} erased {erased:.2f}")

# %%
t = np.arange(comp.force.shape[1]) * erasing.DT
fig, (ax_f, ax_e) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
for i, (scene, name) in enumerate(zip(comp.scenes, comp.controller)):
    style = dict(color="tab:red" if name == "kinematic" else "tab:blue",
                 ls="-" if scene.grasp_height == 0.03 else "--")
    label = f"{name}, {100 * scene.grasp_height:.0f} cm higher"
    ax_f.plot(t, comp.force[i], label=label, **style)
    ax_e.plot(t, comp.erased_t[i], **style)
ax_f.axhline(erasing.FORCE_THRESHOLD, color="k", ls=":")
ax_f.set_ylabel("normal force (N)")
ax_e.set_ylabel("erased fraction")
ax_e.set_xlabel("time (s)")
ax_f.legend(fontsize=8)
plt.show()

# %%
# learned vertical stiffness and feed-forward force along the reference timeline: the demos all
# pressed with a similar force, so K_p,zz stays near the prior; the feed-forward force u_z does
# the pressing, and the eraser held higher only costs K_p,zz x (height) of it
kp_zz = comp.gains[0, :, 2, 2]
u_z = comp.mean_force[0, :, 2]
tc = np.arange(len(kp_zz)) * erasing.CONTROL_DT
fig, ax = plt.subplots(figsize=(7, 2.5))
ax.plot(tc, kp_zz, label="learned $K_{p,zz}$ (N/m)")
ax.axhline(erasing.KP0, color="k", ls=":", label="prior gain")
ax.plot(tc, 10 * u_z, label=r"feed-forward $10\,\bar u_z$ (N)")
ax.set_xlabel("time (s)")
ax.legend(fontsize=8)
plt.show()
