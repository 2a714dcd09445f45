"""The overlap head's choice among the candidates, for several weights on the same lists.

Stage 3 selects its export by ``choice_r1`` on ``stage3.rank_val_queries`` validation lists;
this bench scores any weights (the shipped ones, a run's export) on a training run's
validation lists, built as ``run_stage3`` builds them (``stage3.rank_*`` of the run's recorded
config), on that subset and on every list: the coarse-to-fine Recall@1 of those queries, with
the default ``verify_turns``, in one process.

    python bench/choice_recall.py .cache/runs/s17_head small .cache/runs/s17_head/export

The lists follow each weights' own descriptor; with the same descriptor they are the same.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from c2f_jax.model import Network
from c2f_jax.training import checkpointing as ckpt_lib
from c2f_jax.training import head, run_config
from c2f_jax.training.ranking import choice_recall


def choice_recalls(workdir: str | Path, weights: list[str]) -> dict[str, dict]:
    """Per weights (``load_pretrained`` names or folders): ``{"lists", "subset", "all"}``,
    the validation lists' count and the choice recall on the run's subset and on all."""
    config = run_config.load_recorded_config(workdir)
    loaded = {name: ckpt_lib.load_pretrained(name) for name in weights}
    _, val = run_config.load_sets(config, loaded[weights[0]][0])
    out = {}
    for name, (model, params) in loaded.items():
        net = Network(model)
        pairs = head.FeaturePairs(net, params, val, seed=config.seed + 1)
        rank, rows = head.validation_ranking(config, net, params, val, pairs)
        out[name] = {
            "lists": len(rank),
            "subset": choice_recall(net, params, rank, rows),
            "all": choice_recall(net, params, rank, range(len(rank))),
        }
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", help="a training run's workdir (its config.json)")
    parser.add_argument("weights", nargs="+", help="load_pretrained names or export folders")
    args = parser.parse_args(argv)
    for name, r in choice_recalls(args.workdir, args.weights).items():
        print(
            f"{name}: {r['lists']} lists, choice recall {r['subset']:.4f} on the run's "
            f"subset, {r['all']:.4f} on all"
        )


if __name__ == "__main__":
    main()
