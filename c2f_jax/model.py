"""The functional coarse-to-fine API: a frozen :class:`Network` namespace built from a config.

All methods are pure functions of an explicit parameter pytree
``{'encoder': ..., 'descriptor': ..., 'overlap': ...}`` (no mutable state). ``apply_*`` are
the unjitted forms (compose them inside your own ``jit``/``grad``); the short names are the same
functions jitted once per instance::

    net = Network(get_config("small"))
    params = net.init(jax.random.key(0))
    feat = net.encode(params, bev)                      # [B, X, Y, Z] -> [B, h, w, C]
    desc = net.describe(params, feat)                   # [B, h, w, C] -> [B, D]
    desc = net.describe_bev(params, bev)                # the same from the grid, any ``turns``
    entry = net.prepare_candidate(params, feat)         # database side, once per scan
    tau, map_q, map_c = net.verify(params, feat[0], entry)   # cands: [K, h, w, C] or Entry[K]
    views = net.encode_turns(params, bev, turns=2)      # [B, T, h, w, C]: the scan turned T ways
    desc = net.describe_turned(params, views, turns=2)  # [B, D]: summed over the views
    tau, turn = net.verify_turned(params, views[0], entry)   # best tau over the query's views

Fast route for a database: at insertion store ``prepare_candidate(params, feat[None])`` (optionally
``compact.compress``-ed, e.g. bfloat16), stack the ``K`` selected entries along axis 0 and pass
them to ``verify``; raw ``[K, h, w, C]`` features also work but redo the per-scan work each query.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp

from c2f_jax import compact, overlap
from c2f_jax.config import ModelConfig, get_config
from c2f_jax.descriptor import Descriptor, l2_normalize, quarter_turns
from c2f_jax.encoder import Encoder, active_mask, pooled_masks

Params = dict[str, Any]
_JIT: dict[ModelConfig, dict[str, Any]] = {}
# jitted methods and their static arguments
_JITTED: dict[str, tuple[str, ...]] = {
    "encode": (),
    "encode_turns": ("turns",),
    "describe": (),
    "describe_bev": (),
    "describe_turned": ("turns",),
    "overlap_logits": (),
    "prepare_candidate": (),
    "verify": (),
    "verify_turned": (),
    "verify_views": (),
    "verify_pairs": (),
    "feature_mask": (),
}


@dataclasses.dataclass(frozen=True)
class Network:
    """Encoder, descriptor and overlap head of ``config``; hashable, usable as a static jit arg."""

    config: ModelConfig

    def __post_init__(self):
        if isinstance(self.config, str):
            object.__setattr__(self, "config", get_config(self.config))
        if self.config not in _JIT:  # one compile cache per config, shared by equal instances
            _JIT[self.config] = {
                n: jax.jit(getattr(self, f"apply_{n}"), static_argnames=static)
                for n, static in _JITTED.items()
            }
        for name, fn in _JIT[self.config].items():
            object.__setattr__(self, name, fn)

    @property
    def encoder(self) -> Encoder:
        return Encoder(self.config.encoder)

    @property
    def descriptor(self) -> Descriptor:
        return Descriptor(self.config.descriptor)

    def init(self, rng: jax.Array) -> Params:
        """All parameters ``{'encoder', 'descriptor', 'overlap'}``, float32, drawn from ``rng``.

        Kernels ~ N(0, 1/fan_in) (those of :data:`ZERO_AT_INIT` 0), NetVLAD centres ~ N(0, 1/C),
        biases 0, norm scales 1. One normal draw for the whole tree (compiles in a fraction of
        per-layer initializers' time).
        """
        params = _init_params(self.param_shapes(), rng)
        if self.config.overlap.similarity_temperature > 0:
            params["overlap"] = overlap.similarity_init(params["overlap"])
        return params

    def param_shapes(self) -> Params:
        """``ShapeDtypeStruct`` tree of the parameters (nothing allocated)."""
        h, w, c = self.config.feature_shape
        key = jax.random.key(0)
        bev = jax.ShapeDtypeStruct((1, *self.config.voxel.shape), jnp.float32)
        turns = self.config.descriptor.turns
        feat = jax.ShapeDtypeStruct((1, turns, h, w, c), jnp.float32)
        mask = jax.ShapeDtypeStruct((1, turns, h, w), jnp.bool_)
        return {
            "encoder": jax.eval_shape(self.encoder.init, key, bev)["params"],
            "descriptor": jax.eval_shape(self.descriptor.init, key, feat, mask)["params"],
            "overlap": overlap.param_shapes(self.config.overlap, c),
        }

    def param_counts(self, params: Params) -> dict[str, int]:
        """Number of parameters per network (arrays or ``ShapeDtypeStruct`` leaves)."""
        return {k: sum(int(x.size) for x in jax.tree.leaves(v)) for k, v in params.items()}

    # ------------------------------------------------------------------ unjitted pure forms
    def apply_encode(self, params: Params, bev: jax.Array) -> jax.Array:
        """``[B, X, Y, Z]`` occupancy (uint8/float) -> ``[B, h, w, C]`` float32, 0 at empty cells."""
        self._check(bev, self.config.voxel.shape, "bev")
        return self.encoder.apply({"params": params["encoder"]}, bev)

    def apply_feature_mask(self, x: jax.Array) -> jax.Array:
        """Occupied cells ``[B, h, w]`` bool of a BEV ``[B, X, Y, Z]`` or a feature ``[B, h, w, C]``."""
        if x.shape[-3:] == self.config.voxel.shape:
            pools = sum(1 for p, _, _ in self.config.encoder.blocks if p)
            return pooled_masks(active_mask(x), pools)[-1][..., 0] > 0
        if x.shape[-3:] == self.config.feature_shape:
            return jnp.any(x != 0, axis=-1)
        raise ValueError(
            f"feature_mask: shape {x.shape} is neither a BEV {self.config.voxel.shape} "
            f"nor a feature {self.config.feature_shape} of config {self.config.name!r}"
        )

    def apply_encode_turns(
        self, params: Params, bev: jax.Array, turns: int | None = None
    ) -> jax.Array:
        """``[B, X, Y, Z]`` -> ``[B, T, h, w, C]``: the features of the scan turned ``T = turns``
        ways (default: the descriptor's ``turns``; see :func:`~c2f_jax.descriptor.quarter_turns`).
        View 0 is :meth:`apply_encode` of the scan as it is."""
        self._check(bev, self.config.voxel.shape, "bev")
        turns = self.config.descriptor.turns if turns is None else turns
        turned = [jnp.rot90(bev, k, axes=(1, 2)) for k in quarter_turns(turns)]
        feat = self.apply_encode(params, jnp.concatenate(turned))
        return feat.reshape(len(turned), bev.shape[0], *feat.shape[1:]).swapaxes(0, 1)

    def apply_describe(
        self, params: Params, feat: jax.Array, mask: jax.Array | None = None
    ) -> jax.Array:
        """Views ``[B, T, h, w, C]`` from :meth:`apply_encode_turns` (or ``[B, h, w, C]`` when the
        config has ``turns = 1``) + masks of the same lead shape (default: nonzero cells) ->
        ``[B, D]``, L2-normalized."""
        turns = self.config.descriptor.turns
        if feat.ndim == 4 and turns == 1:
            feat, mask = feat[:, None], None if mask is None else mask[:, None]
        if feat.ndim != 5 or feat.shape[1] != turns:
            raise ValueError(
                f"feat: config {self.config.name!r} describes {turns} turned views, expected "
                f"[B, {turns}, h, w, C] (encode_turns), got {tuple(feat.shape)}"
            )
        b = feat.shape[0]
        self._check(feat.reshape(b * turns, *feat.shape[2:]), self.config.feature_shape, "feat")
        mask = self.apply_feature_mask(feat) if mask is None else mask
        return self.descriptor.apply({"params": params["descriptor"]}, feat, mask)

    def apply_describe_turned(self, params: Params, views: jax.Array, turns: int = 2) -> jax.Array:
        """Descriptor of a scan from its ``[B, T, h, w, C]`` views (:meth:`apply_encode_turns`,
        ``T >= turns``) -> ``[B, D]``: the L2-normalized sum of the descriptors of the views
        turned by :func:`~c2f_jax.descriptor.quarter_turns` ``(turns)`` (every ``T // turns``-th).

        The grid is centred on the sensor, so turning the scan by one of those turns permutes
        the views: the result is exactly invariant to it (``turns = 2``: reverse revisits),
        though the encoder is not. ``turns = 1`` is :meth:`apply_describe` of view 0, or of the
        views a descriptor config with ``turns > 1`` pools (such a config is invariant already
        and takes only ``turns = 1``).
        """
        pooled = self.config.descriptor.turns
        if views.ndim != 5 or views.shape[1] % max(turns, pooled):
            raise ValueError(
                f"describe_turned: need [B, T, h, w, C] views with T a multiple of "
                f"{max(turns, pooled)} (encode_turns), got {tuple(views.shape)}"
            )
        b, t = views.shape[:2]
        if pooled > 1:
            if turns != 1:
                raise ValueError(
                    f"describe_turned: config {self.config.name!r} already pools {pooled} "
                    f"turned views; use turns=1"
                )
            return self.apply_describe(params, views[:, :: t // pooled])
        chosen = views[:, :: t // turns]
        desc = self.apply_describe(params, chosen.reshape(b * turns, 1, *views.shape[2:]))
        return l2_normalize(jnp.sum(desc.reshape(b, turns, -1), axis=1))

    def apply_describe_bev(self, params: Params, bev: jax.Array) -> jax.Array:
        """``[B, X, Y, Z]`` -> ``[B, D]``: :meth:`apply_describe` of :meth:`apply_encode_turns`."""
        return self.apply_describe(params, self.apply_encode_turns(params, bev))

    def apply_prepare_candidate(
        self, params: Params, feat: jax.Array, mask: jax.Array | None = None
    ) -> overlap.Entry:
        """Verify-ready database entry of ``[h, w, C]`` or ``[K, h, w, C]`` features (float32)."""
        if feat.ndim == 4:
            return jax.vmap(lambda f, m: self.apply_prepare_candidate(params, f, m))(
                feat, self.apply_feature_mask(feat) if mask is None else mask
            )
        self._check(feat, self.config.feature_shape, "feat", batched=False)
        cfg = self.config.overlap
        return overlap.prepare(
            params["overlap"], feat, mask, cfg.max_cells, cfg.similarity_temperature
        )

    def apply_overlap_logits(
        self,
        params: Params,
        feat_p: jax.Array,
        feat_q: jax.Array,
        mask_p: jax.Array | None = None,
        mask_q: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """Per-cell overlap logits ``([B, h, w], [B, h, w])`` of pairs; mask the loss by ``feature_mask``."""
        p = self.apply_prepare_candidate(params, feat_p, mask_p)
        q = self.apply_prepare_candidate(params, feat_q, mask_q)
        folded, grid = overlap.fold(params["overlap"]), self.config.feature_shape[:2]
        return jax.vmap(lambda a, b: overlap.pair_logits(params["overlap"], a, b, grid, folded))(
            p, q
        )

    def apply_verify(self, params: Params, query_feat: jax.Array, cand_feats):
        """Overlap of one query with ``K`` candidates as ONE ``vmap`` over ``K``.

        ``query_feat`` ``[h, w, C]``; ``cand_feats`` ``[K, h, w, C]`` features (any float dtype)
        or an :class:`~c2f_jax.overlap.Entry` with leading axis ``K`` from
        :meth:`prepare_candidate`, optionally :func:`c2f_jax.compact.compress`-ed. Returns
        ``(tau [K], map_q [K, h, w], map_c [K, h, w])``; maps are 0 at empty cells.
        """
        ov = params["overlap"]
        query = self.apply_prepare_candidate(params, query_feat)
        cands = self._candidate_entries(params, cand_feats)
        folded, grid = overlap.fold(ov), self.config.feature_shape[:2]
        return jax.vmap(lambda c: overlap.pair_verify(ov, query, c, grid, folded))(cands)

    def apply_verify_turned(
        self, params: Params, query_views: jax.Array, cand_feats, penalty: jax.Array | None = None
    ):
        """Best overlap over the query's turned views: ``query_views`` ``[T, h, w, C]``
        (:meth:`apply_encode_turns` of one scan), candidates as in :meth:`apply_verify`;
        ``penalty`` ``[T]`` (optional) is subtracted from each view's tau before the maximum.

        Returns ``(tau [K], turn [K])``: the highest tau of each candidate over the views and
        the index of the view that gave it. The overlap head is not rotation-equivariant, so a
        reverse revisit scores far higher against the query turned by 180 degrees.
        """
        taus = self.apply_verify_views(params, query_views, cand_feats)
        if penalty is not None:
            taus = taus - jnp.asarray(penalty, taus.dtype)[:, None]
        return jnp.max(taus, axis=0), jnp.argmax(taus, axis=0)

    def apply_verify_views(self, params: Params, query_views: jax.Array, cand_feats) -> jax.Array:
        """``[T, K]`` tau of each of the query's views ``[T, h, w, C]`` against each candidate
        (as in :meth:`apply_verify_turned`, before the maximum)."""
        if not isinstance(cand_feats, overlap.Entry):  # prepare the candidates once, not per view
            self._check(cand_feats, self.config.feature_shape, "cand_feats")
            cand_feats = self.apply_prepare_candidate(params, cand_feats)
        return jnp.stack([self.apply_verify(params, v, cand_feats)[0] for v in query_views])

    def apply_verify_pairs(
        self, params: Params, query_views: jax.Array, cand_feats, views: jax.Array
    ) -> jax.Array:
        """``[K, n]`` tau of each candidate against ``n`` of the query's views ``[T, h, w, C]``:
        entry ``[k, j]`` verifies candidate ``k`` against view ``views[k, j]`` (``views``
        ``[K, n]`` int), one ``vmap`` over the ``K n`` pairs; :meth:`apply_verify_views` at those
        entries, with ``n / T`` of its pairs."""
        queries = self.apply_prepare_candidate(params, query_views)
        cands = self._candidate_entries(params, cand_feats)
        count, per = views.shape
        paired_q = jax.tree.map(lambda x: x[views.reshape(-1)], queries)
        paired_c = jax.tree.map(lambda x: jnp.repeat(x, per, axis=0), cands)
        ov, grid = params["overlap"], self.config.feature_shape[:2]
        folded = overlap.fold(ov)
        taus = jax.vmap(lambda q, c: overlap.pair_verify(ov, q, c, grid, folded)[0])(
            paired_q, paired_c
        )
        return taus.reshape(count, per)

    apply_encoder = apply_encode
    apply_descriptor = apply_describe

    def _candidate_entries(self, params: Params, cand_feats) -> overlap.Entry:
        """Float32 entries of candidates given as features or (compressed) entries."""
        if isinstance(cand_feats, overlap.Entry):
            return compact.decompress(cand_feats)
        self._check(cand_feats, self.config.feature_shape, "cand_feats")
        return self.apply_prepare_candidate(params, cand_feats)

    def _check(self, x, shape, what: str, batched: bool = True):
        want = (x.ndim == len(shape) + 1) if batched else (x.ndim == len(shape))
        if not want or tuple(x.shape[-len(shape) :]) != tuple(shape):
            lead = "[B, ...]" if batched else "unbatched"
            raise ValueError(
                f"{what}: expected {lead} shape ending in {tuple(shape)} for config "
                f"{self.config.name!r}, got {tuple(x.shape)}"
            )


# kernels of inputs added to a trained network's features: zero, so they change nothing at first
ZERO_AT_INIT = ("/layout/kernel",)  # the descriptor's (of each member of an ensemble)


@functools.partial(jax.jit, static_argnums=0)
def _init_draw(shapes: tuple, rng: jax.Array) -> list[jax.Array]:
    sizes = [math.prod(shape) for _, shape in shapes]
    noise = jax.random.normal(rng, (sum(sizes),), jnp.float32)
    out, start = [], 0
    for (name, shape), size in zip(shapes, sizes):
        if name.endswith(("bias", *ZERO_AT_INIT)):
            out.append(jnp.zeros(shape, jnp.float32))
        elif name.endswith("scale"):
            out.append(jnp.ones(shape, jnp.float32))
        else:
            fan_in = shape[-1] if name.endswith("centers") else math.prod(shape[:-1])
            out.append(noise[start : start + size].reshape(shape) / math.sqrt(fan_in))
        start += size
    return out


def _init_params(shapes: Params, rng: jax.Array) -> Params:
    flat, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    spec = tuple(
        ("/".join(str(getattr(k, "key", k)) for k in path), tuple(leaf.shape))
        for path, leaf in flat
    )
    return jax.tree.unflatten(treedef, _init_draw(spec, rng))


def init(config: ModelConfig, rng: jax.Array) -> Params:
    """Functional alias of :meth:`Network.init`."""
    return Network(config).init(rng)
