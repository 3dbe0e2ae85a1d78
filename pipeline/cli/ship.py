"""``fr3d ship-students``: train the shipped students (A2, A6) on the full world, copy them into weights/ with
their cards (see :mod:`pipeline.studies.ship`). The flags are :class:`pipeline.studies.ship.ShipConfig`'s fields.
``fr3d ship-teacher``: the motion curriculum's teacher becomes the default, scored beside the previous one, with
its curves and card (:mod:`pipeline.studies.ship_teacher`; flags: its ``ShipTeacherConfig``'s fields)."""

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


def _ship_teacher(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.studies.ship_teacher import ShipTeacherConfig, ship_teacher

    r = ship_teacher(config_from_args(ShipTeacherConfig, args))
    print(f"teacher: {r['weights']} (card {r['card']}; scores in {r['work']})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.studies import ship, ship_teacher

    p = sub.add_parser("ship-students", help="train the shipped students on the full world; weights/ and cards",
                       description=ship.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p, ship.ShipConfig)
    p.set_defaults(func=_ship)

    p = sub.add_parser("ship-teacher", help="the motion curriculum's teacher becomes the default: weights/, curves, card",
                       description=ship_teacher.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p, ship_teacher.ShipTeacherConfig)
    p.set_defaults(func=_ship_teacher)
