"""tpsn_jax: differentiable non-rigid registration (TPS, TPS-RPM, TPSN) in JAX.

One way to register: :func:`register` on arrays or :class:`Cloud` s, set up by
a static :class:`Config` and a :class:`Params` pytree, returning one
:class:`Registration`; :func:`solve` is the same registration as a traceable
function for your own ``jit``/``vmap``/``grad``.  The named algorithms
(:func:`tps_rpm`, :func:`tpsn_rpm`, ...) keep their paper/lfd semantics.
"""

# ---- registering: clouds, settings, one boundary, one result ---------------------------------
from tpsn_jax._src.cloud import Cloud as Cloud
from tpsn_jax._src.config import Config as Config
from tpsn_jax._src.config import Params as Params
from tpsn_jax._src.boundary import register as register
from tpsn_jax._src.solve import solve as solve
from tpsn_jax._src.solve import solve_batch as solve_batch
from tpsn_jax._src.register import Registration as Registration

# ---- the named algorithms (expert layer) --------------------------------------------------------
from tpsn_jax._src.methods import tps_rpm as tps_rpm
from tpsn_jax._src.methods import tps_rpm_bij as tps_rpm_bij
from tpsn_jax._src.methods import tpsn_rpm as tpsn_rpm
from tpsn_jax._src.methods import tps_rpm_then_tpsn as tps_rpm_then_tpsn
from tpsn_jax._src.methods import tps_rpma as tps_rpma
from tpsn_jax._src.anneal import RPMTrace as RPMTrace
from tpsn_jax._src.normal_anneal import TPSNTrace as TPSNTrace
from tpsn_jax._src.assign import outlier_sinkhorn as outlier_sinkhorn
from tpsn_jax._src.tps import ThinPlateSpline as ThinPlateSpline
from tpsn_jax._src.tps import affine_spline as affine_spline
from tpsn_jax._src.tps import fit_tps as fit_tps
from tpsn_jax._src.normals import TPSNSpline as TPSNSpline
from tpsn_jax._src.normals import fit_tpsn as fit_tpsn
from tpsn_jax._src.kernels import kernel_grad as kernel_grad
from tpsn_jax._src.kernels import kernel_hessian as kernel_hessian
from tpsn_jax._src.kernels import kernel_matrix as kernel_matrix
from tpsn_jax._src.kernels import kernel_value as kernel_value
from tpsn_jax._src.kernels import pairwise_sqdist as pairwise_sqdist
from tpsn_jax._src.large import farthest_point_indices as farthest_point_indices
from tpsn_jax._src.linalg import loglinspace as loglinspace
from tpsn_jax._src.checks import checked as checked

# ---- warping trajectories -----------------------------------------------------------------------
from tpsn_jax._src.trajectory import AffineMap as AffineMap
from tpsn_jax._src.trajectory import Composition as Composition
from tpsn_jax._src.trajectory import compose as compose
from tpsn_jax._src.trajectory import nearest_rotation as nearest_rotation
from tpsn_jax._src.trajectory import warp_jacobian as warp_jacobian
from tpsn_jax._src.trajectory import warp_points as warp_points
from tpsn_jax._src.trajectory import warp_poses as warp_poses
from tpsn_jax._src.trajectory import warp_vectors as warp_vectors

# ---- learning from several demonstrations -------------------------------------------------------
from tpsn_jax._src.dtw import DTWResult as DTWResult
from tpsn_jax._src.dtw import alignment_index as alignment_index
from tpsn_jax._src.dtw import dtw as dtw
from tpsn_jax._src.dtw import soft_dtw as soft_dtw
from tpsn_jax._src.dtw import trajectory_cost_matrix as trajectory_cost_matrix
from tpsn_jax._src.impedance import ImpedanceResult as ImpedanceResult
from tpsn_jax._src.impedance import impedance_torque as impedance_torque
from tpsn_jax._src.impedance import joint_space_gains as joint_space_gains
from tpsn_jax._src.impedance import learn_impedance as learn_impedance
from tpsn_jax._src.multidemo import MultiDemoResult as MultiDemoResult
from tpsn_jax._src.multidemo import MultiDemoTrace as MultiDemoTrace
from tpsn_jax._src.multidemo import trajectory_aware_registration as trajectory_aware_registration
from tpsn_jax._src.transfer import TransferConfig as TransferConfig
from tpsn_jax._src.transfer import TransferResult as TransferResult
from tpsn_jax._src.transfer import transfer_demos as transfer_demos

# ---- devices ------------------------------------------------------------------------------------
from tpsn_jax._src.sharding import ShardedMap as ShardedMap
from tpsn_jax._src.sharding import batch_mesh as batch_mesh
from tpsn_jax._src.sharding import shard_batch as shard_batch
from tpsn_jax._src.sharding import sharded_vmap as sharded_vmap

from tpsn_jax import clouds as clouds  # noqa: E402
from tpsn_jax import datasets as datasets  # noqa: E402

__version__ = "0.2.0"
