"""Matplotlib figures (public module): ``import tpsn_jax.plot as tp``.

Every function returns the ``Figure`` (and saves a PNG when given ``path``);
nothing is shown, so headless scripts and CI never block.
"""

from tpsn_jax._src.plot import plot_clouds_3d as plot_clouds_3d
from tpsn_jax._src.plot import plot_registration as plot_registration
from tpsn_jax._src.plot import plot_success_curves as plot_success_curves
from tpsn_jax._src.plot import plot_trace as plot_trace
from tpsn_jax._src.plot import plot_warp_2d as plot_warp_2d
from tpsn_jax._src.plot import save_figure as save_figure
