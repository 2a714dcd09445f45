"""BEV encoder: multi-layer occupancy ``[B, X, Y, Z]`` -> BEV feature ``[B, h, w, C]``.

Residual bottleneck blocks (1x1 ci->co/4, kxk, 1x1 ->co, each normalized; a 1x1 projection
shortcut; add; ReLU), downsampling only by 3x3/stride-2 max-pooling, then a 3x3 conv with bias
and no norm (paper Sec. III-A; the authors' released design).

The authors use submanifold sparse convolutions: outputs exist only at active cells (cells
with at least one occupied voxel, max-pooled to each resolution). Dense convs emulate that by
zeroing every normalized output at inactive cells, so inactive cells carry exactly zero
features and never leak into later layers, the descriptor or the overlap head.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from c2f_jax.config import EncoderConfig


def active_mask(bev: jax.Array) -> jax.Array:
    """``[B, X, Y, Z]`` occupancy -> ``[B, X, Y, 1]`` float mask of cells with any voxel."""
    return (jnp.max(bev, axis=-1, keepdims=True) > 0).astype(jnp.float32)


def pool(x: jax.Array) -> jax.Array:
    """3x3 / stride-2 max-pooling of ``[B, H, W, C]`` -> ``[B, ceil(H/2), ceil(W/2), C]``."""
    return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))


def pooled_masks(mask: jax.Array, num_pools: int) -> list[jax.Array]:
    """The active mask ``[B, X, Y, 1]`` at every resolution, from full down ``num_pools`` times."""
    masks = [mask]
    for _ in range(num_pools):
        masks.append(pool(masks[-1]))
    return masks


class MaskedNorm(nn.Module):
    """Group norm whose statistics run over the active cells of each scan only.

    Why not batch norm: batch norm keeps running statistics (mutable state) and couples the
    scans of a batch; the authors' code even uses per-scan batch statistics at inference. A
    per-scan masked group norm (``groups=0``: one group per channel, i.e. exactly those
    per-scan statistics at batch size 1) needs no state, behaves the same in training and at
    inference, and ignores the empty cells that dominate a BEV grid.
    """

    groups: int = 0
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        g = c if self.groups <= 0 else self.groups
        if c % g:
            raise ValueError(f"MaskedNorm: {c} channels not divisible into {g} groups")
        flat, m = x.reshape(b, h * w, c), mask.reshape(b, h * w)
        # one pass of sums as mat-vec products; E[x^2] - E[x]^2 per group
        s1 = (m[:, None] @ flat)[:, 0].reshape(b, g, c // g).sum(-1)
        s2 = (m[:, None] @ (flat * flat))[:, 0].reshape(b, g, c // g).sum(-1)
        count = jnp.maximum(jnp.sum(m, axis=1, keepdims=True) * (c // g), 1.0)
        mean = s1 / count
        inv = jax.lax.rsqrt(jnp.maximum(s2 / count - mean * mean, 0.0) + self.eps)
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        a = jnp.repeat(inv, c // g, axis=1) * scale
        shift = bias - jnp.repeat(mean, c // g, axis=1) * a
        return (x * a[:, None, None] + shift[:, None, None]) * mask


class Bottleneck(nn.Module):
    """Residual bottleneck block on ``[B, H, W, ci]`` -> ``[B, H, W, co]`` at active cells."""

    kernel: int
    channels: int
    groups: int = 0

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        mid = self.channels // 4
        k = self.kernel

        def conv_norm(y, ch, size, name):
            y = nn.Conv(ch, (size, size), padding="SAME", use_bias=False, name=f"{name}_conv")(y)
            return MaskedNorm(self._groups(ch), name=f"{name}_norm")(y, mask)

        y = nn.relu(conv_norm(x, mid, 1, "reduce"))
        y = nn.relu(conv_norm(y, mid, k, "spatial"))
        y = conv_norm(y, self.channels, 1, "expand")
        shortcut = conv_norm(x, self.channels, 1, "shortcut")
        return nn.relu(y + shortcut)

    def _groups(self, ch: int) -> int:
        return 0 if self.groups <= 0 else min(self.groups, ch)


class Encoder(nn.Module):
    """``[B, X, Y, Z]`` occupancy (any dtype) -> ``[B, h, w, C]`` float32, zero at inactive cells."""

    config: EncoderConfig

    @nn.compact
    def __call__(self, bev: jax.Array) -> jax.Array:
        cfg = self.config
        x = bev.astype(jnp.float32)
        mask = active_mask(x)
        ones = jnp.ones_like(mask)
        for i, (pool_first, kernel, channels) in enumerate(cfg.blocks):
            if pool_first:
                x, mask = pool(x), pool(mask)
                ones = ones[:, ::2, ::2]
            m = mask if cfg.submanifold else ones
            x = Bottleneck(kernel, channels, cfg.norm_groups, name=f"block{i}")(x, m)
        x = nn.Conv(cfg.out_channels, (3, 3), padding="SAME", name="head")(x)
        return x * mask
