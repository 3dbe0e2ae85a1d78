"""The ``fr3d`` console script: the stage commands of ``pipeline.cli`` plus the flow-level ``demo``."""

from __future__ import annotations

import argparse
import sys

from pipeline import cli as stage_cli


def _demo(args) -> int:
    from flows.demo import demo_flow
    from flows.shutdown import stop_temporary_server
    from pipeline.stages.ingest import IngestSummary, SplitIngest
    from pipeline.infra.machine import machine_description, matmul_gflops

    # These machines vary ~1.7x from day to day: the yardstick first, so every wall time below can be read
    # against it (docs/performance.md).
    print(f"machine: {machine_description()['summary']}; dense fp32 matmul {matmul_gflops():.0f} GFLOP/s", flush=True)
    try:
        result = demo_flow(scale=args.scale, workers=args.workers)
    finally:
        # Before the summary, not at exit: else Prefect's drain and stop notices are the demo's last lines.
        stop_temporary_server()
    ing = result["ingest"]
    summary = IngestSummary(ing["dataset"], ing["root"], [SplitIngest(**s) for s in ing["splits"]])
    print("\nManifest summary")
    print("\n".join(summary.lines()))
    print("\nToken stores")
    for t in result["tokens"]:
        print(f"  {t['store']}: {t['frames']} frames extracted now, {t['bytes'] / 1e6:.1f} MB")
    print("\nStudents")
    for s in result["students"]:
        print(f"  {s['variant']}: {s['weights']}")
    print(f"\nReport: {result['report']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """The flow-level ``demo`` command, beside the stage commands."""
    p = sub.add_parser(
        "demo",
        help="run the main job on the embedded default (render -> ingest -> extract -> train -> evaluate -> report)",
        description="The whole pipeline on the embedded synthetic world, as Prefect flows.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--scale", type=float, default=1.0, help="multiplies the number of sequences per split")
    p.add_argument("--workers", type=int, default=2, help="parallel render processes")
    p.set_defaults(func=_demo)


def build_parser() -> argparse.ArgumentParser:
    """The stage commands (``pipeline.cli.COMMAND_MODULES``) and ``demo``."""
    return stage_cli.build_parser(extra=(register,))


def main(argv: list[str] | None = None) -> int:
    return stage_cli.run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
