"""``fr3d ship-students``: train the shipped students (A2, A6) on the full world, copy them into weights/ with
their cards (see :mod:`pipeline.studies.ship`). The flags are :class:`pipeline.studies.ship.ShipConfig`'s fields."""

from __future__ import annotations

import argparse


def _ship(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.studies.ship import ShipConfig, ship_students

    r = ship_students(config_from_args(ShipConfig, args))
    for sid, w in r["weights"].items():
        print(f"{sid}: {w} (card {w[: -len('.safetensors')]}.md)")
    print(f"report: {r['report']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.studies import ship
    from pipeline.infra.config_args import add_config_arguments

    p = sub.add_parser("ship-students", help="train the shipped students on the full world; weights/ and cards",
                       description=ship.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p, ship.ShipConfig)
    p.set_defaults(func=_ship)
