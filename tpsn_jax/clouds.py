"""Point clouds in and out (public module): ``import tpsn_jax.clouds as tc``.

See :mod:`tpsn_jax._src.clouds` for the conventions.
"""

from tpsn_jax._src.clouds import Normals as Normals
from tpsn_jax._src.clouds import PaddedClouds as PaddedClouds
from tpsn_jax._src.clouds import bucket_size as bucket_size
from tpsn_jax._src.clouds import estimate_normals as estimate_normals
from tpsn_jax._src.clouds import load_cloud as load_cloud
from tpsn_jax._src.clouds import load_mesh as load_mesh
from tpsn_jax._src.clouds import pad_clouds as pad_clouds
from tpsn_jax._src.clouds import sample_surface as sample_surface
from tpsn_jax._src.clouds import save_cloud as save_cloud
from tpsn_jax._src.clouds import select_normal_sites as select_normal_sites
from tpsn_jax._src.clouds import voxel_downsample as voxel_downsample
from tpsn_jax._src.clouds import with_normals as with_normals
