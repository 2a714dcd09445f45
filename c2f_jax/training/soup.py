"""Weight averaging ("model soup") of exported checkpoints that share their other networks.

Several descriptor heads trained on the same frozen encoder from the same start (stage 2 with
``init_from``) can be averaged parameter by parameter into one head of the same size: no extra
inference cost, unlike an ensemble. The networks not averaged are taken from the first
checkpoint and must be identical in all of them, so a head is never averaged across encoders.

    python -m c2f_jax.training.soup OUT DIR_1 DIR_2 [...] [--networks descriptor]
    python -m c2f_jax.training.soup OUT BASE DONOR --graft   # BASE with DONOR's descriptor
    python -m c2f_jax.training.soup OUT DIR_1 DIR_2 --stack  # both descriptors, concatenated

``--graft`` takes ``networks`` from the second checkpoint and the rest from the first, unaveraged:
a head trained in one run on the encoder and the other heads of another. ``--stack`` keeps every
checkpoint's descriptor as a member of one ensemble (``DescriptorConfig.members``): heads
trained apart from different starts, which averaging would not keep, at the cost of one more
head per member.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax.training.checkpointing import (
    CONFIG_FILE,
    PARAMS_FILE,
    export_pretrained,
    pretrained_dir,
)
from c2f_jax.training.checkpointing import load_pretrained as load_checkpoint

Params = dict[str, Any]


def average_params(trees: Sequence[Any]) -> Any:
    """Elementwise mean (float32) of pytrees of identical structure and shapes."""
    if not trees:
        raise ValueError("average_params: no parameter trees given")
    structure = jax.tree.structure(trees[0])
    for i, tree in enumerate(trees[1:], 1):
        if jax.tree.structure(tree) != structure:
            raise ValueError(f"average_params: tree {i} has another structure than tree 0")
        for a, b in zip(jax.tree.leaves(trees[0]), jax.tree.leaves(tree), strict=True):
            if a.shape != b.shape:
                raise ValueError(f"average_params: tree {i} has a leaf {b.shape}, tree 0 {a.shape}")
    return jax.tree.map(
        lambda *xs: jnp.mean(jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), axis=0),
        *trees,
    )


def soup(params: Sequence[Params], networks: Sequence[str] = ("descriptor",)) -> Params:
    """``params[0]`` with each of ``networks`` replaced by its mean over all of ``params``.

    Raises ``ValueError`` if a network is unknown or one not averaged differs between them.
    """
    _check_shared(params, networks, "soup", "averaging")
    return {**params[0], **{n: average_params([p[n] for p in params]) for n in networks}}


def stack(params: Sequence[Params]) -> Params:
    """``params[0]`` with the descriptor heads of all of ``params`` as the members
    ``member0 ...`` of one ensemble (:class:`~c2f_jax.descriptor.Descriptor`, ``members``).

    Raises ``ValueError`` if a network other than the descriptor differs between them.
    """
    _check_shared(params, ("descriptor",), "stack", "stacking")
    return {
        **params[0],
        "descriptor": {f"member{i}": p["descriptor"] for i, p in enumerate(params)},
    }


def _check_shared(params: Sequence[Params], networks: Sequence[str], tool: str, verb: str) -> None:
    """Raise ``ValueError`` unless every network but ``networks`` is identical in all ``params``."""
    first = params[0]
    unknown = sorted(set(networks) - set(first))
    if unknown:
        raise ValueError(
            f"{tool}: unknown networks {unknown}; the checkpoints have {sorted(first)}"
        )
    for i, other in enumerate(params[1:], 1):
        for name in sorted(set(first) - set(networks)):
            same = jax.tree.structure(first[name]) == jax.tree.structure(other[name]) and all(
                np.array_equal(np.asarray(a), np.asarray(b))
                for a, b in zip(jax.tree.leaves(first[name]), jax.tree.leaves(other[name]))
            )
            if not same:
                raise ValueError(
                    f"{tool}: checkpoint {i} has another {name!r} than checkpoint 0; "
                    f"{verb} {list(networks)} is only meaningful on shared {name!r} weights"
                )


def graft(base: Params, donor: Params, networks: Sequence[str] = ("descriptor",)) -> Params:
    """``base`` with each of ``networks`` taken from ``donor``; the others may differ.

    Raises ``ValueError`` if a network is unknown or its structure differs between the two.
    """
    unknown = sorted(set(networks) - (set(base) & set(donor)))
    if unknown:
        raise ValueError(f"graft: unknown networks {unknown}; the checkpoints have {sorted(base)}")
    for name in networks:
        if jax.tree.structure(base[name]) != jax.tree.structure(donor[name]):
            raise ValueError(f"graft: the donor's {name!r} has another structure than the base's")
    return {**base, **{n: donor[n] for n in networks}}


MODES = ("soup", "graft", "stack")


def soup_checkpoints(
    out: str | Path,
    directories: Sequence[str | Path],
    networks: Sequence[str] = ("descriptor",),
    labels: Sequence[str] | None = None,
    mode: str = "soup",
) -> Path:
    """Average ``networks`` of the exported ``directories`` (same model config) into ``out``
    (``mode="soup"``), take them from the second of two (``"graft"``, :func:`graft`), or make
    their descriptors one ensemble (``"stack"``, :func:`stack`; ``members`` in the exported
    config). ``labels`` (default: the folders) name them in the exported training record.
    Refuses an ``out`` that already holds a checkpoint."""
    if mode not in MODES:
        raise ValueError(f"soup: mode must be one of {MODES}, got {mode!r}")
    grafted, stacked = mode == "graft", mode == "stack"
    if stacked and tuple(networks) != ("descriptor",):
        raise ValueError(
            f"soup: --stack makes an ensemble of descriptors only, not {list(networks)}"
        )
    if len(directories) < 2 or (grafted and len(directories) != 2):
        raise ValueError(
            "soup: give a base and a donor checkpoint folder"
            if grafted
            else "soup: give at least two checkpoint folders"
        )
    if (Path(out) / CONFIG_FILE).exists():
        raise FileExistsError(f"{out}: already holds a checkpoint; write the new one elsewhere")
    loaded = [load_checkpoint(str(d)) for d in directories]
    config = loaded[0][0]
    for d, (other, _) in zip(directories[1:], loaded[1:]):
        if other != config:
            raise ValueError(f"{Path(d) / CONFIG_FILE}: another model config than {directories[0]}")
    if stacked and config.descriptor.members != 1:
        raise ValueError(
            f"{directories[0]}: its descriptor is an ensemble already; stack single heads"
        )
    dtypes = {str(v.dtype) for v in np.load(Path(directories[0]) / PARAMS_FILE).values()}
    parents = [
        json.loads((Path(d) / CONFIG_FILE).read_text()).get("training", {}) for d in directories
    ]
    meta = {
        **parents[0],
        mode: {
            "of": [str(d) for d in (labels or directories)],
            "networks": list(networks),
            "parents": [{k: v for k, v in m.items() if k != "config"} for m in parents],
        },
    }
    trees = [p for _, p in loaded]
    if stacked:
        merged = stack(trees)
        members = dataclasses.replace(config.descriptor, members=len(trees))
        config = dataclasses.replace(config, descriptor=members)
    elif grafted:
        merged = graft(trees[0], trees[1], networks)
    else:
        merged = soup(trees, networks)
    return export_pretrained(out, config, merged, meta, dtypes.pop() if len(dtypes) == 1 else None)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", help="folder to write params.npz + model_config.json to")
    parser.add_argument("checkpoints", nargs="+", help="exported folders (or shipped names)")
    parser.add_argument("--networks", nargs="+", default=["descriptor"])
    how = parser.add_mutually_exclusive_group()
    how.add_argument(
        "--graft",
        dest="mode",
        action="store_const",
        const="graft",
        default="soup",
        help="take the networks from the second checkpoint",
    )
    how.add_argument(
        "--stack",
        dest="mode",
        action="store_const",
        const="stack",
        help="concatenate the descriptors: an ensemble",
    )
    args = parser.parse_args(argv)
    try:
        directories = [_resolve(c) for c in args.checkpoints]
        path = soup_checkpoints(args.out, directories, args.networks, args.checkpoints, args.mode)
    except (FileNotFoundError, FileExistsError, ValueError) as err:
        raise SystemExit(f"soup: {err}") from err
    nets = ", ".join(args.networks)
    if args.mode == "stack":
        print(f"{path}: the descriptors of {len(directories)} checkpoints as one ensemble")
    elif args.mode == "graft":
        print(f"{path}: {nets} of {args.checkpoints[1]} on {args.checkpoints[0]}")
    else:
        print(f"{path}: {nets} averaged over {len(directories)} checkpoints")


def _resolve(name: str) -> Path:
    """A checkpoint folder, or the folder of the shipped weights called ``name``."""
    path = pretrained_dir(name)
    if (path / CONFIG_FILE).is_file():
        return path
    raise FileNotFoundError(f"{name}: neither an exported checkpoint folder nor shipped weights")


if __name__ == "__main__":
    main()
