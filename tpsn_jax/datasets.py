"""Synthetic scenes and point clouds (public module): ``from tpsn_jax import datasets``.

The generators that the notebooks, benchmarks and tests use; all are seeded
and return NumPy arrays (float64) in metres unless stated.

* Registration clouds: :func:`rope_on_table` ``(n_rope + n_table, 3)``, a rope on
  a table patch; :func:`perturbed_copy` a test scene from it (smooth warp, noise,
  missing points, outliers) with the ground truth; :func:`smooth_warp` the warp
  alone, ``(n, d) -> (n, d)``.
* Demonstrations: :func:`demo_set`, K wiping demos (clouds ``(K, n, 3)``, poses
  ``(K, T, 4, 4)``, forces ``(K, T, 3)`` in N) and a test cloud.
* The 2-D toys of the TPSN paper's Fig. 2: :func:`fig2_scenes`, each a pair of
  :class:`Outline` (points, normal sites, unit normals, corners; ``unit`` metres
  per outline unit, 1 cm by default).
* Multi-demonstration tasks (seed 001's box pick and towel fold):
  :func:`box_pick_task`, :func:`towel_fold_task` and their "varied" versions
  seen by a head camera, :func:`box_pick_varied_task`,
  :func:`towel_fold_varied_task` (padded clouds ``(K, n, 3)`` with masks
  ``(K, n)``, trajectories ``(K, T, 3)``); :data:`TOWEL` is the towel's
  ``(length, width)`` and :func:`along_towel` a point's coordinate along a
  towel's axis.
* The curved-table scenes of the TPSN paper's Fig. 6: a :class:`Table`
  (``z = top + A cos(pi (y - crest_y) / P)``), a :class:`Scene` (a rope or towel
  on it) from :func:`rope_layout` + :func:`drape_rope` or :func:`towel_layout`,
  and :func:`observe`, what the registration sees of it (an
  :class:`Observation`: object points ``(n, 3)``, normal sites ``(k, 3)`` and
  unit normals ``(k, 3)``).
"""

from tpsn_jax._src.curved_scenes import Observation as Observation
from tpsn_jax._src.curved_scenes import Scene as Scene
from tpsn_jax._src.curved_scenes import Table as Table
from tpsn_jax._src.curved_scenes import drape_rope as drape_rope
from tpsn_jax._src.curved_scenes import observe as observe
from tpsn_jax._src.curved_scenes import rope_layout as rope_layout
from tpsn_jax._src.curved_scenes import towel_layout as towel_layout
from tpsn_jax._src.multidemo_scenes import TOWEL as TOWEL
from tpsn_jax._src.multidemo_scenes import along_towel as along_towel
from tpsn_jax._src.multidemo_scenes import box_pick_task as box_pick_task
from tpsn_jax._src.multidemo_scenes import box_pick_varied_task as box_pick_varied_task
from tpsn_jax._src.multidemo_scenes import towel_fold_task as towel_fold_task
from tpsn_jax._src.multidemo_scenes import towel_fold_varied_task as towel_fold_varied_task
from tpsn_jax._src.synthetic import demo_set as demo_set
from tpsn_jax._src.synthetic import perturbed_copy as perturbed_copy
from tpsn_jax._src.synthetic import rope_on_table as rope_on_table
from tpsn_jax._src.synthetic import smooth_warp as smooth_warp
from tpsn_jax._src.toys import Outline as Outline
from tpsn_jax._src.toys import fig2_scenes as fig2_scenes
