"""tpsn_jax: differentiable non-rigid registration (TPS, TPS-RPM, TPSN) in JAX.

Every stage is a pure function of arrays and pytrees: ``jit``, ``vmap`` and
``grad`` apply.  Public names are re-exported here one by one.
"""

from tpsn_jax._src.anneal import RegistrationResult as RegistrationResult
from tpsn_jax._src.anneal import RPMTrace as RPMTrace
from tpsn_jax._src.anneal import tps_rpm as tps_rpm
from tpsn_jax._src.anneal import tps_rpm_bij as tps_rpm_bij
from tpsn_jax._src.assign import outlier_sinkhorn as outlier_sinkhorn
from tpsn_jax._src.kernels import kernel_grad as kernel_grad
from tpsn_jax._src.kernels import kernel_hessian as kernel_hessian
from tpsn_jax._src.kernels import kernel_matrix as kernel_matrix
from tpsn_jax._src.kernels import kernel_value as kernel_value
from tpsn_jax._src.kernels import pairwise_sqdist as pairwise_sqdist
from tpsn_jax._src.linalg import loglinspace as loglinspace
from tpsn_jax._src.normal_anneal import TPSNTrace as TPSNTrace
from tpsn_jax._src.normal_anneal import tps_rpm_then_tpsn as tps_rpm_then_tpsn
from tpsn_jax._src.normal_anneal import tps_rpma as tps_rpma
from tpsn_jax._src.normal_anneal import tpsn_rpm as tpsn_rpm
from tpsn_jax._src.normals import TPSNSpline as TPSNSpline
from tpsn_jax._src.normals import fit_tpsn as fit_tpsn
from tpsn_jax._src.tps import ThinPlateSpline as ThinPlateSpline
from tpsn_jax._src.tps import affine_spline as affine_spline
from tpsn_jax._src.tps import fit_tps as fit_tps

__version__ = "0.1.0"
