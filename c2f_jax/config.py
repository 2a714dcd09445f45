"""Configuration: frozen, hashable dataclasses (safe as static jit arguments).

One place for defaults. ``get_config(name)`` returns a preset: ``paper`` (the sizes of the
paper, Sec. IV-C), ``small`` (a CPU-trainable variant over the same crop) and ``tiny``
(for tests).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class VoxelConfig:
    """Multi-layer occupancy BEV: a crop of the sensor frame cut into ``shape`` cells.

    Axis order of the grid is ``[X, Y, Z]``: row ``i`` runs along the sensor's x (forward),
    column ``j`` along y (left), channel ``k`` along z (up).
    """

    x_range: tuple[float, float] = (-50.0, 50.0)
    y_range: tuple[float, float] = (-50.0, 50.0)
    z_range: tuple[float, float] = (-4.0, 3.0)
    shape: tuple[int, int, int] = (256, 256, 32)

    @property
    def cell_size(self) -> tuple[float, float, float]:
        """Metres per cell along x, y, z."""
        lo_hi = (self.x_range, self.y_range, self.z_range)
        return tuple((hi - lo) / n for (lo, hi), n in zip(lo_hi, self.shape))  # type: ignore[return-value]


@dataclass(frozen=True)
class EncoderConfig:
    """Residual BEV encoder. ``blocks``: (max-pool before the block, kernel size, out channels).

    ``norm_groups``: groups of the masked group norm (0: one group per channel, i.e. a masked
    instance norm over the occupied cells, which is what batch norm with per-scan statistics
    computes at batch size 1). ``submanifold``: zero every conv output at inactive cells.
    """

    blocks: tuple[tuple[bool, int, int], ...] = (
        (False, 11, 64),
        (True, 11, 64),
        (False, 7, 128),
        (True, 7, 128),
        (False, 5, 256),
        (True, 5, 256),
    )
    out_channels: int = 512
    norm_groups: int = 0
    submanifold: bool = True

    def __post_init__(self):
        if not self.blocks:
            raise ValueError("EncoderConfig.blocks must name at least one block")
        for _, kernel, channels in self.blocks:
            if kernel % 2 != 1 or channels % 4 != 0:
                raise ValueError(
                    f"EncoderConfig: need odd kernels and channels divisible by 4, got {kernel}, {channels}"
                )


TURNS = (1, 2, 4)  # views of a scan: as it is, + turned 180 degrees, + every quarter turn


@dataclass(frozen=True)
class DescriptorConfig:
    """Attention-guided descriptor: self-attention, NetVLAD, FC, L2 normalization.

    ``range_frequencies``: 0 (the paper) or the number of sine/cosine pairs of the cell's
    distance from the sensor added to its feature; ``distance_bins``: 0 (the paper) or the
    number of bins of the distance between two cells whose learned bias the self-attention adds;
    ``layout_bins``: 0 (the paper) or the number of distance bins of the occupancy around each
    cell whose learned projection is added to its feature (see :mod:`c2f_jax.descriptor`).
    ``turns``: 1 (the paper) describes the BEV feature of the scan; 2 (or 4) pools the cells of
    the features of the scan and of the scan turned by 180 degrees (by every quarter turn), so
    the descriptor of a scan turned that way is the same: a reverse revisit looks like a
    same-direction one. It costs one encoder pass per turn.
    ``members``: 1 (the paper) or the number of such heads, each of width ``dim``, whose
    descriptors are concatenated (``[B, members * dim]``, still unit-norm): an ensemble of
    independently trained heads (:mod:`c2f_jax.training.soup` ``--stack``).
    """

    mlp_hidden: int = 512
    clusters: int = 32
    dim: int = 1024
    context_gating: bool = True
    range_frequencies: int = 0
    distance_bins: int = 0
    layout_bins: int = 0
    turns: int = 1
    members: int = 1

    @property
    def output_dim(self) -> int:
        """Width of the descriptor: ``members * dim``."""
        return self.members * self.dim

    def __post_init__(self):
        if self.members < 1:
            raise ValueError(f"DescriptorConfig.members must be >= 1, got {self.members}")
        if self.turns not in TURNS:
            raise ValueError(f"DescriptorConfig.turns must be one of {TURNS}, got {self.turns}")
        if min(self.distance_bins, self.layout_bins) < 0:
            raise ValueError(
                "DescriptorConfig: distance_bins and layout_bins must be >= 0, got "
                f"{self.distance_bins} and {self.layout_bins}"
            )


@dataclass(frozen=True)
class OverlapConfig:
    """Cross-attention overlap head with a conv classification head.

    ``attn_dim``: width of the query/key projections; ``mlp_hidden``: hidden width of the
    fusion MLP ``cat(f, att) -> hidden -> C`` (the value projection maps straight to it);
    ``head_hidden``: channels of the first 3x3 conv of the classification head;
    ``max_cells``: cap on the occupied cells a scan attends over (those nearest the sensor are
    kept; 0 = all ``h*w``). Exact whenever a scan has at most that many occupied cells.
    ``similarity_temperature``: 0 is the paper's ``softmax(q k^T / sqrt(d))``; ``t > 0`` centres
    each scan's query/key rows over its cells, L2-normalizes them and uses ``softmax(t cos)``,
    with query and key projections tied and the fusion MLP a difference detector at init (a
    from-scratch head then attends to the matching cell instead of near-uniformly).
    """

    attn_dim: int = 64
    mlp_hidden: int = 128
    head_hidden: int = 64
    max_cells: int = 768
    similarity_temperature: float = 0.0


@dataclass(frozen=True)
class ModelConfig:
    """The whole model: BEV grid, encoder, descriptor, overlap head and ``top_k`` candidates."""

    name: str = "paper"
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    overlap: OverlapConfig = field(default_factory=OverlapConfig)
    top_k: int = 25

    def __post_init__(self):
        pools = sum(1 for pool, _, _ in self.encoder.blocks if pool)
        h, w, _ = self.voxel.shape
        if h % 2**pools or w % 2**pools:
            raise ValueError(
                f"ModelConfig {self.name!r}: BEV {self.voxel.shape[:2]} not divisible by 2**{pools} pools"
            )
        if self.top_k < 1:
            raise ValueError(f"ModelConfig {self.name!r}: top_k must be >= 1, got {self.top_k}")

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """``[h, w, C]`` of the BEV feature the encoder produces."""
        pools = sum(1 for pool, _, _ in self.encoder.blocks if pool)
        h, w, _ = self.voxel.shape
        return (h // 2**pools, w // 2**pools, self.encoder.out_channels)

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)


PAPER = ModelConfig()

SMALL = ModelConfig(
    name="small",
    voxel=VoxelConfig(shape=(128, 128, 16)),
    encoder=EncoderConfig(
        blocks=(
            (False, 7, 32),
            (True, 7, 32),
            (False, 5, 64),
            (True, 5, 64),
            (False, 3, 128),
            (True, 3, 128),
        ),
        out_channels=256,
    ),
    descriptor=DescriptorConfig(mlp_hidden=256, clusters=32, dim=256, range_frequencies=4),
    overlap=OverlapConfig(
        attn_dim=64, mlp_hidden=64, head_hidden=64, max_cells=0, similarity_temperature=20.0
    ),
)

TINY = ModelConfig(
    name="tiny",
    voxel=VoxelConfig(shape=(32, 32, 8)),
    encoder=EncoderConfig(blocks=((False, 3, 8), (True, 3, 16), (True, 3, 16)), out_channels=32),
    descriptor=DescriptorConfig(mlp_hidden=32, clusters=4, dim=32),
    overlap=OverlapConfig(attn_dim=16, mlp_hidden=16, head_hidden=8, max_cells=0),
    top_k=5,
)

PRESETS: dict[str, ModelConfig] = {c.name: c for c in (PAPER, SMALL, TINY)}


def get_config(name: str) -> ModelConfig:
    """The preset model config called ``name`` (``paper``, ``small`` or ``tiny``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown config {name!r}; choose one of {sorted(PRESETS)}") from None
