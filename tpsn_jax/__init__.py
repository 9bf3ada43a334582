"""tpsn_jax: differentiable non-rigid registration (TPS, TPS-RPM, TPSN) in JAX.

Every stage is a pure function of arrays and pytrees: ``jit``, ``vmap`` and
``grad`` apply.  Public names are re-exported here one by one.
"""

from tpsn_jax._src.anneal import RegistrationResult as RegistrationResult
from tpsn_jax._src.anneal import RPMTrace as RPMTrace
from tpsn_jax._src.anneal import tps_rpm as tps_rpm
from tpsn_jax._src.anneal import tps_rpm_bij as tps_rpm_bij
from tpsn_jax._src.anneal import tps_rpm_auto as tps_rpm_auto
from tpsn_jax._src.anneal import AUTO_DEFAULTS as AUTO_DEFAULTS
from tpsn_jax._src.assign import outlier_sinkhorn as outlier_sinkhorn
from tpsn_jax._src.checks import checked as checked
from tpsn_jax._src.dtw import DTWResult as DTWResult
from tpsn_jax._src.dtw import alignment_index as alignment_index
from tpsn_jax._src.dtw import dtw as dtw
from tpsn_jax._src.dtw import soft_dtw as soft_dtw
from tpsn_jax._src.dtw import trajectory_cost_matrix as trajectory_cost_matrix
from tpsn_jax._src.impedance import ImpedanceResult as ImpedanceResult
from tpsn_jax._src.impedance import impedance_torque as impedance_torque
from tpsn_jax._src.impedance import joint_space_gains as joint_space_gains
from tpsn_jax._src.impedance import learn_impedance as learn_impedance
from tpsn_jax._src.kernels import kernel_grad as kernel_grad
from tpsn_jax._src.kernels import kernel_hessian as kernel_hessian
from tpsn_jax._src.kernels import kernel_matrix as kernel_matrix
from tpsn_jax._src.kernels import kernel_value as kernel_value
from tpsn_jax._src.kernels import pairwise_sqdist as pairwise_sqdist
from tpsn_jax._src.large import SubsampledRegistration as SubsampledRegistration
from tpsn_jax._src.large import farthest_point_indices as farthest_point_indices
from tpsn_jax._src.large import tps_rpm_bij_subsampled as tps_rpm_bij_subsampled
from tpsn_jax._src.linalg import loglinspace as loglinspace
from tpsn_jax._src.multidemo import MultiDemoResult as MultiDemoResult
from tpsn_jax._src.multidemo import MultiDemoTrace as MultiDemoTrace
from tpsn_jax._src.multidemo import trajectory_aware_registration as trajectory_aware_registration
from tpsn_jax._src.normal_anneal import TPSNTrace as TPSNTrace
from tpsn_jax._src.normal_anneal import tps_rpm_then_tpsn as tps_rpm_then_tpsn
from tpsn_jax._src.normal_anneal import tps_rpma as tps_rpma
from tpsn_jax._src.normal_anneal import tpsn_rpm as tpsn_rpm
from tpsn_jax._src.normals import TPSNSpline as TPSNSpline
from tpsn_jax._src.normals import fit_tpsn as fit_tpsn
from tpsn_jax._src.sharding import ShardedMap as ShardedMap
from tpsn_jax._src.sharding import batch_mesh as batch_mesh
from tpsn_jax._src.sharding import shard_batch as shard_batch
from tpsn_jax._src.sharding import sharded_vmap as sharded_vmap
from tpsn_jax._src.tps import ThinPlateSpline as ThinPlateSpline
from tpsn_jax._src.trajectory import AffineMap as AffineMap
from tpsn_jax._src.trajectory import Composition as Composition
from tpsn_jax._src.trajectory import compose as compose
from tpsn_jax._src.trajectory import nearest_rotation as nearest_rotation
from tpsn_jax._src.trajectory import warp_jacobian as warp_jacobian
from tpsn_jax._src.trajectory import warp_points as warp_points
from tpsn_jax._src.trajectory import warp_poses as warp_poses
from tpsn_jax._src.trajectory import warp_vectors as warp_vectors
from tpsn_jax._src.transfer import TransferConfig as TransferConfig
from tpsn_jax._src.transfer import TransferResult as TransferResult
from tpsn_jax._src.transfer import transfer_demos as transfer_demos
from tpsn_jax._src.tps import affine_spline as affine_spline
from tpsn_jax._src.tps import fit_tps as fit_tps

# gradient modes through the annealing (checkpointing, implicit differentiation)
from tpsn_jax._src.implicit import GRAD_MODES as GRAD_MODES
from tpsn_jax._src.implicit import tps_rpm_grad as tps_rpm_grad
from tpsn_jax._src.implicit import tpsn_rpm_grad as tpsn_rpm_grad

# the high-level API: register() and point clouds
from tpsn_jax._src.register import Registration as Registration
from tpsn_jax._src.register import register as register
from tpsn_jax._src.register import register_batch as register_batch
from tpsn_jax import clouds as clouds  # noqa: E402
from tpsn_jax import datasets as datasets  # noqa: E402

__version__ = "0.1.0"


# ---- batched registration against a bank of demonstrations -----------------------------
from tpsn_jax._src.batch import DemoBank as DemoBank  # noqa: E402
from tpsn_jax._src.batch import prepare_demos as prepare_demos  # noqa: E402
from tpsn_jax._src.batch import register_many as register_many  # noqa: E402
from tpsn_jax._src.batch import register_to_demos as register_to_demos  # noqa: E402
