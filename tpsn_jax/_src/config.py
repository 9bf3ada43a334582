"""What a registration runs (``Config``, static) and with which hyper-parameters (``Params``, a pytree).

Every registration method reads the same two objects: :class:`Config` selects
the compiled program (method, iteration counts, gradient mode: hashable, a
``jit`` static argument) and :class:`Params` holds every continuous
hyper-parameter (arrays: ``vmap`` a sweep over it, differentiate through it).
Each default is written once, in :data:`DEFAULTS`, per method; a method ignores
the fields it does not use.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

METHODS = ("auto", "tps", "tps-rpm", "tps-rpm-bij", "tpsn", "tpsn-rpm", "tps-rpm-then-tpsn",
           "tps-rpma")
NORMAL_METHODS = ("tpsn", "tpsn-rpm", "tps-rpm-then-tpsn", "tps-rpma")
KNOWN_CORRESPONDENCE = ("tps", "tpsn")
POINT_METHODS = ("auto", "tps-rpm", "tps-rpm-bij")  # annealed, points only: max_points applies
GRAD_MODES = ("unroll", "remat", "implicit")
INITS = ("median_scale", "translation")
NORMAL_SCALES = ("point_fit", "previous_warp")


@dataclasses.dataclass(frozen=True)
class Config:
    """The static part of a registration (hashable: one compiled program per value).

    Attributes:
      method: one of :data:`METHODS` (``"auto"``: unit-free robust TPS-RPM;
        ``"tps"``/``"tpsn"``: known correspondences; ``"tps-rpm"``,
        ``"tps-rpm-bij"``, ``"tpsn-rpm"``, ``"tps-rpm-then-tpsn"``,
        ``"tps-rpma"``: the annealed methods).
      n_iter: outer annealing iterations (None: 95 for ``"auto"``, TPS-RPM's
        annealing rate 0.93 over its capped temperature ratio; else lfd's 20).
      em_iter: E/M steps per outer iteration.
      sinkhorn_iters: Sinkhorn sweeps per E-step.
      normalize: register in the unit box of the two clouds' union (centre
        and largest side of its bounding box) with every length-valued
        hyper-parameter in unit-box units, and rewrite the warp exactly in
        the caller's units (the one normalisation of the package).  False
        runs the method in the caller's units (lfd's defaults are for
        metres; the expert functions such as :func:`~tpsn_jax.tps_rpm`
        default to False).  ``"auto"`` always works in the unit box.
      grad_mode: how reverse mode goes through the anneal: ``"unroll"``
        (store every iteration), ``"remat"`` (recompute each outer iteration:
        memory ``O(1)`` in ``n_iter``) or ``"implicit"`` (implicit
        differentiation of the last fixed point; one-sided TPS-RPM only).
      implicit_iters: adjoint fixed-point sweeps of ``"implicit"``.
      sign_invariant: normal methods treat ``u`` and ``-u`` as the same normal.
      uniform_weights: every point weight ``1/n`` in the M-step (the reference
        GPU path's approximation; bidirectional TPS-RPM).
      init: the initial affine map, ``"median_scale"`` (lfd) or
        ``"translation"`` (None: ``"translation"`` for ``"auto"``, else lfd's).
      normal_scale: TPSN-RPM's target normal length rule, ``"point_fit"`` (the
        paper's eq. 13) or ``"previous_warp"`` (an ablation).
      rigid_iter: ``"auto"``'s rigid first stage: temperatures of the rigid
        anneal before the TPS annealing (0: none; None: 20).
      rigid_select: ``"auto"`` also anneals from ``init`` and keeps the run
        whose target likelihood is higher (None: True).
      fused: run ``"tps-rpm-bij"`` on the fused Pallas kernels (float32, at
        most 256 points a cloud; interpret mode off a GPU: correct, slow);
        gradients go through the pure-JAX loop.
      max_points: the point methods (``"auto"``, ``"tps-rpm"``,
        ``"tps-rpm-bij"``) on farthest-point subsets of at most this many
        points of each cloud (None: the whole clouds); the warp applies to
        any points, ``correspondence`` is between the subsets
        (``Registration.source_index`` / ``target_index``).  Host-side: not
        available under ``jit``.
      refine: with ``max_points``, E/M steps of the forward warp on the full
        clouds at the anneal's final temperature and bend (0: the subsets'
        fit); it needs the dense full ``n x m`` block (``MemoryError`` up
        front where that does not fit).
    """

    method: str = "auto"
    n_iter: Optional[int] = None
    em_iter: int = 1
    sinkhorn_iters: int = 10
    normalize: bool = True
    grad_mode: str = "unroll"
    implicit_iters: int = 30
    sign_invariant: bool = False
    uniform_weights: bool = False
    init: Optional[str] = None
    normal_scale: str = "point_fit"
    rigid_iter: Optional[int] = None
    rigid_select: Optional[bool] = None
    fused: bool = False
    max_points: Optional[int] = None
    refine: int = 3

    def __post_init__(self):
        method = str(self.method).replace("_", "-")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        object.__setattr__(self, "method", method)
        from tpsn_jax._src import validate  # noqa: PLC0415 (config stays free of the checks)

        # every integral scalar (NumPy integers too), stored as a Python int: one hash per value
        for name, minimum, optional in (("n_iter", 1, True), ("em_iter", 1, False),
                                        ("sinkhorn_iters", 1, False), ("implicit_iters", 1, False),
                                        ("rigid_iter", 0, True), ("max_points", 4, True),
                                        ("refine", 0, False)):
            value = getattr(self, name)
            if value is None and optional:
                continue
            object.__setattr__(self, name, validate.count(value, name, minimum))
        for name, options in (("grad_mode", GRAD_MODES), ("normal_scale", NORMAL_SCALES)):
            if getattr(self, name) not in options:
                raise ValueError(f"{name} must be one of {options}, got {getattr(self, name)!r}")
        if self.init is not None and self.init not in INITS:
            raise ValueError(f"init must be one of {INITS} or None, got {self.init!r}")
        if self.grad_mode == "implicit" and method not in ("tps-rpm", "auto"):
            raise ValueError("grad_mode='implicit' supports the one-sided TPS-RPM methods only "
                             f"('tps-rpm', 'auto'), got method={method!r}")
        if self.grad_mode == "remat" and method not in ("tps-rpm", "tps-rpm-bij", "tpsn-rpm"):
            raise ValueError("grad_mode='remat' supports 'tps-rpm', 'tps-rpm-bij' and "
                             f"'tpsn-rpm', got method={method!r}")
        if self.normalize is False and method == "auto":
            raise ValueError("method='auto' always works in the unit box (normalize=False "
                             "is not available for it)")
        if self.uniform_weights and method != "tps-rpm-bij":
            raise ValueError("uniform_weights=True needs method='tps-rpm-bij'")
        for name in ("normalize", "rigid_select", "sign_invariant", "uniform_weights", "fused"):
            value = getattr(self, name)
            if not isinstance(value, bool) and not (value is None and name == "rigid_select"):
                raise TypeError(f"{name} must be True or False, got {value!r}")
        if self.fused and method != "tps-rpm-bij":
            raise ValueError(f"fused=True needs method='tps-rpm-bij', got method={method!r}")
        if self.max_points is not None and method not in POINT_METHODS:
            raise ValueError(f"max_points needs one of the point methods {POINT_METHODS} (dense "
                             f"point assignments), got method={method!r}")
        if self.fused and self.max_points is not None:
            raise ValueError("fused=True and max_points cannot be combined")

    @property
    def iterations(self) -> int:
        """``n_iter`` with the method's default filled in."""
        if self.n_iter is not None:
            return self.n_iter
        return AUTO_ITERATIONS if self.method == "auto" else 20

    @property
    def initial_map(self) -> str:
        """``init`` with the method's default filled in."""
        if self.init is not None:
            return self.init
        return "translation" if self.method == "auto" else "median_scale"

    @property
    def rigid_stage(self) -> tuple:
        """``(rigid_iter, rigid_select)`` with ``"auto"``'s defaults filled in."""
        return (20 if self.rigid_iter is None else self.rigid_iter,
                True if self.rigid_select is None else self.rigid_select)

    def replace(self, **changes) -> "Config":
        """A copy with ``changes`` (unknown names raise ``TypeError``)."""
        from tpsn_jax._src import validate  # noqa: PLC0415 (config stays free of the checks)

        validate.unknown_names(changes, [f.name for f in dataclasses.fields(self)],
                               "Config.replace()", "; Config has no field of that name")
        return dataclasses.replace(self, **changes)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Continuous hyper-parameters of every method (a pytree of scalars and ``(d,)`` arrays).

    Lengths are in the cloud's units (metres for lfd's defaults), or unit-box
    units when :attr:`Config.normalize` is on; temperatures in squared
    lengths; normal temperatures in units of ``|v - u|^2`` (unitless).

    Attributes:
      bend_init, bend_final: bending coefficient, log-spaced over the
        iterations (``"tps"``/``"tpsn"``: ``bend_final`` is the coefficient).
      temp_init, temp_final: temperature schedule (``"auto"``: ``temp_final``
        is replaced by ``temp_spacing * h^2``, ``h`` the median point spacing,
        at most ``temp_ratio`` below ``temp_init``).
      rot_coef: ``(d,)`` rotation coefficients.
      outlier_prior, outlier_frac: the outlier Sinkhorn's prior and marginal
        fraction (``"auto"``: ``outlier_frac=1`` lets the balancing estimate it).
      normal_temp_init, normal_temp_final, beta_init, beta_final,
        normal_outlier_prior, normal_outlier_frac: TPSN-RPM's normal schedule.
      beta: ``"tps-rpm-then-tpsn"``'s normal weight.
      normal_gate: ``"tps-rpm-then-tpsn"``'s cosine gate on normal pairs.
      eps: ``"tps-rpma"``'s offset of the artificial points along the normals.
      temp_spacing, temp_ratio, prior_power: ``"auto"``'s temperature rule
        and outlier-prior exponent.
      rigid_temp_init, rigid_temp_end: ``"auto"``'s rigid stage: its first
        temperature, and its last as a multiple of the TPS stage's first.
      normal_coef: ``"tpsn"``'s weight of the normal terms.
    """

    bend_init: jax.Array
    bend_final: jax.Array
    temp_init: jax.Array
    temp_final: jax.Array
    rot_coef: jax.Array
    outlier_prior: jax.Array
    outlier_frac: jax.Array
    normal_temp_init: jax.Array
    normal_temp_final: jax.Array
    beta_init: jax.Array
    beta_final: jax.Array
    normal_outlier_prior: jax.Array
    normal_outlier_frac: jax.Array
    beta: jax.Array
    normal_gate: jax.Array
    eps: jax.Array
    temp_spacing: jax.Array
    temp_ratio: jax.Array
    prior_power: jax.Array
    rigid_temp_init: jax.Array
    rigid_temp_end: jax.Array
    normal_coef: jax.Array

    @classmethod
    def default(cls, method: str = "auto", dim: int = 3, dtype=None) -> "Params":
        """The defaults of ``method`` for ``dim``-dimensional clouds (:data:`DEFAULTS`)."""
        method = Config(method=method).method
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim!r}")
        dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
        values = dict(_COMMON, **DEFAULTS[method])
        rot = values["rot_coef"]
        if rot == "lfd":
            rot = (1e-4, 1e-4, 1e-1)[:dim] if dim == 3 else (1e-4, 1e-4)
        values["rot_coef"] = jnp.broadcast_to(jnp.asarray(rot, dtype), (dim,))
        return cls(**{k: (v if k == "rot_coef" else jnp.asarray(v, dtype))
                      for k, v in values.items()})

    def replace(self, **changes) -> "Params":
        """A copy with ``changes`` (unknown names raise ``TypeError``; ``rot_coef``
        may be a scalar, broadcast to ``(d,)``)."""
        from tpsn_jax._src import validate  # noqa: PLC0415 (config stays free of the checks)

        validate.unknown_names(changes, [f.name for f in dataclasses.fields(self)],
                               "Params.replace()", "; Params has no field of that name")

        out = {}
        for key, value in changes.items():
            old = getattr(self, key)
            arr = validate._as_array(value, key)  # kind checks before any cast
            validate.float_dtype(arr, key)
            if key == "rot_coef":
                if arr.ndim != 0 and tuple(arr.shape) != tuple(old.shape):
                    raise ValueError(f"rot_coef must be a scalar or have shape {tuple(old.shape)},"
                                     f" got {tuple(arr.shape)}")
                out[key] = jnp.broadcast_to(jnp.asarray(arr, old.dtype), old.shape)
            else:
                if arr.ndim != 0:
                    raise ValueError(f"{key} must be a scalar, got shape {tuple(arr.shape)}")
                out[key] = jnp.asarray(arr, old.dtype)
        return dataclasses.replace(self, **out)


# "auto"'s annealing iterations: Chui-Rangarajan's rate 0.93 per iteration over the capped
# temperature ratio 1e3 (chosen in round v6 of benchmarks/accuracy.py's tuning set)
AUTO_ITERATIONS = 95

# lfd's TPS-RPM defaults (metre-scale tabletop clouds), shared by the annealed methods
_COMMON = dict(bend_init=0.1, bend_final=1e-4, temp_init=0.01, temp_final=1e-4, rot_coef="lfd",
               outlier_prior=0.1, outlier_frac=1e-2, normal_temp_init=0.5,
               normal_temp_final=0.02, beta_init=1e-4, beta_final=1e-2,
               normal_outlier_prior=0.1, normal_outlier_frac=1e-2, beta=1e-3, normal_gate=0.5,
               eps=0.01, temp_spacing=0.03, temp_ratio=1e3, prior_power=0.0,
               rigid_temp_init=0.1, rigid_temp_end=1.0, normal_coef=1.0)

DEFAULTS = {
    # chosen on the tuning set of benchmarks/accuracy.py (round v5: both warp families), scored
    # on its separate test set
    "auto": dict(bend_final=3e-4, rot_coef=1e-4, outlier_prior=1e-4, outlier_frac=1.0),
    "tps": dict(bend_final=1e-4, rot_coef=0.0),
    "tpsn": dict(bend_final=1e-4, rot_coef=0.0),
    "tps-rpm": {},
    "tps-rpm-bij": {},
    # a uniform rotation coefficient: lfd's stiff z term resists the tilts normals reveal
    "tpsn-rpm": dict(rot_coef=1e-4),
    "tps-rpm-then-tpsn": {},
    "tps-rpma": {},
}
