"""The ``aegdn`` command: model summary (and, as they land, training, evaluation, prediction, benchmarks).

Each sub-command is a small function that parses its arguments into the core's typed configs and calls
the library; nothing algorithmic lives here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from collections.abc import Callable, Sequence

__all__ = ["build_parser", "main"]

Handler = Callable[[argparse.Namespace], int]


def _add_model_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--modality", choices=["depth", "rgb", "rgbd"], default="rgbd", help="input channels")
    parser.add_argument("--dense-layers", type=int, default=18, help="bottleneck layers L in the dense block")
    parser.add_argument(
        "--attention", action=argparse.BooleanOptionalAction, default=True, help="spatial and channel attention"
    )
    parser.add_argument("--input-size", type=int, default=300, help="square network input, pixels")


def _model_info(args: argparse.Namespace) -> int:
    from aegdn_core.complexity import summarize
    from aegdn_core.model import ModelConfig

    try:
        config = ModelConfig(
            modality=args.modality,
            dense_layers=args.dense_layers,
            attention=args.attention,
            input_size=args.input_size,
        )
    except ValueError as err:
        print(f"aegdn model-info: {err}", file=sys.stderr)
        return 2
    summary = summarize(config)
    if args.json:
        print(json.dumps(dataclasses.asdict(summary)))
        return 0
    rows = [
        ("architecture", summary.architecture),
        ("modality", summary.modality),
        ("dense layers (L)", str(summary.dense_layers)),
        ("attention", "on" if summary.attention else "off"),
        ("input", f"{summary.input_size}×{summary.input_size}"),
        ("parameters", f"{summary.parameters:,}"),
        ("multiply-accumulates", f"{summary.macs:,} ({summary.macs / 1e9:.2f} G)"),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(prog="aegdn", description="AE-GDN grasp detection tools")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    commands = parser.add_subparsers(dest="command", required=True)

    info = commands.add_parser("model-info", help="parameters and true multiply-accumulates of a model variant")
    _add_model_arguments(info)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(handler=_model_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``aegdn`` console script."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")
    handler: Handler = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
