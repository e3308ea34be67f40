"""Write a versioned demonstration set (:mod:`hgd_jax.demos.dataset`) to a directory.

    python -m experiments.make_demos --out data_cache/demos_val_1 --split val
    python -m experiments.make_demos --out DIR [--per-category N] [--seed S] [--mano MANO_RIGHT.pkl]

Every object of the split (first ``--per-category`` per category) x every task, one
demonstration each (:func:`hgd_jax.demos.generate_demo`); resumable.  Prints the number of
demonstrations, the set's digest and how many P_region points lie on the demonstrated part.
"""
from __future__ import annotations

import argparse
import os

import numpy as np

from hgd_jax.demos import DemoConfig, write_demo_set
from hgd_jax.hand import loader as hand_loader


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--per-category", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--categories", default=None, help="comma-separated (default all)")
    ap.add_argument("--tasks", default=None, help="comma-separated (default use,hold,liftup,handover)")
    ap.add_argument("--mano", default=None, help="MANO_RIGHT.pkl (default: built-in hand)")
    ap.add_argument("--max-tries", type=int, default=None,
                    help=f"candidates per demo (default {DemoConfig().max_tries}; 4 rebuilds the sets "
                         "written with 4)")
    return ap


def main(argv=None) -> dict:
    a = parser().parse_args(argv)
    model = None
    hand = "builtin"
    if a.mano:
        model, hand = hand_loader.hand_model(a.mano), os.path.basename(a.mano)
    m = write_demo_set(a.out, a.split, a.per_category, a.seed,
                       None if a.categories is None else a.categories.split(","),
                       None if a.tasks is None else a.tasks.split(","), model=model, hand_name=hand,
                       config=DemoConfig() if a.max_tries is None else DemoConfig(max_tries=a.max_tries))
    on = np.mean([e["region_on_part"] for e in m["entries"]])
    print(f"{m['num_demos']} demos -> {a.out} (digest {m['digest'][:12]}; P_region on the part: {100 * on:.0f} %)")
    return m


if __name__ == "__main__":
    main()
