"""``fr3d ship-students``: train the shipped students (A2, A6) on the full world, copy them into weights/ with
their cards (see :mod:`pipeline.ship`)."""

from __future__ import annotations

import argparse


def _ship(args) -> int:
    from pipeline.ship import ship_students

    r = ship_students(variants=tuple(args.variants), seed=args.seed, splits=tuple(args.splits))
    for sid, w in r["weights"].items():
        print(f"{sid}: {w} (card {w[: -len('.safetensors')]}.md)")
    print(f"report: {r['report']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline import ship

    p = sub.add_parser("ship-students", help="train the shipped students on the full world; weights/ and cards",
                       description=ship.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", default=["A2", "A6"], choices=["A2", "A6"], help="which students")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--splits", nargs="+", default=list(ship.SHIP_SPLITS), help="splits the cards' scores come from")
    p.set_defaults(func=_ship)
