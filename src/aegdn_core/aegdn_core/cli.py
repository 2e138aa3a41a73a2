"""The ``aegdn`` command: model summary, training, evaluation, prediction and benchmarks.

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

from aegdn_core.threads import WAIT_POLICIES, request_openmp_wait

__all__ = ["build_parser", "main"]

Handler = Callable[[argparse.Namespace], int]
# The benchmark measures the machine as one the process has to itself (aegdn_core.threads).
BENCHMARK_OMP_WAIT = "spin"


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


def _benchmark(args: argparse.Namespace) -> int:
    refused = request_openmp_wait(args.omp_wait)
    if refused:
        logging.getLogger("aegdn_core.benchmark").warning("--omp-wait %s not applied: %s", args.omp_wait, refused)
    from aegdn_core.benchmark import BenchmarkConfig, format_table, parse_backend_list, run_benchmark
    from aegdn_core.cli_tasks import EXIT_UNUSABLE_WEIGHTS
    from aegdn_core.errors import CheckpointError

    try:
        config = BenchmarkConfig(
            input_size=args.input_size,
            dense_layers=args.dense_layers,
            threads=args.threads,
            warmup=args.warmup,
            repeats=args.repeats,
            scenes=args.scenes,
            peer_scenes=args.peer_scenes,
            device=args.device,
            backends=parse_backend_list(args.backends),
            runtimes=tuple(filter(None, args.runtimes.split(","))) if args.runtimes != "none" else (),
            peers=args.peers,
            weights=args.weights,
            seed=args.seed,
            progress=args.progress and sys.stderr.isatty(),
        )
    except ValueError as err:
        print(f"aegdn benchmark: {err}", file=sys.stderr)
        return 2
    try:
        result = run_benchmark(config)
    except CheckpointError as err:
        print(f"aegdn benchmark: {err}", file=sys.stderr)
        return EXIT_UNUSABLE_WEIGHTS
    print(json.dumps(result.to_dict()) if args.json else format_table(result))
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

    bench = commands.add_parser(
        "benchmark", help="model forward time per inference backend and precision, checked against eager fp32"
    )
    bench.add_argument("--input-size", type=int, default=300, help="square network input, pixels")
    bench.add_argument("--dense-layers", type=int, default=18, help="AE-GDN bottleneck layers L (random weights)")
    bench.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    bench.add_argument(
        "--omp-wait",
        choices=WAIT_POLICIES,
        default=BENCHMARK_OMP_WAIT,
        help="how idle OpenMP threads wait: spin (a machine to itself, the default), passive (shared, as "
        "scripts/env.sh sets for the nodes), or inherit the environment",
    )
    bench.add_argument("--warmup", type=int, default=5, help="untimed rounds first")
    bench.add_argument("--repeats", type=int, default=30, help="timed rounds; medians and p95 over these")
    bench.add_argument("--scenes", type=int, default=100, help="synthetic scenes for the agreement check")
    bench.add_argument("--peer-scenes", type=int, default=20, help="scenes for the peers' agreement check")
    bench.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    bench.add_argument(
        "--backends", default="all", help="comma list of <backend>-<precision> (e.g. fused-bf16), or 'all'"
    )
    bench.add_argument(
        "--runtimes",
        default="onnxruntime-fp32,onnxruntime-int8",
        help="other runtimes timed beside AE-GDN's backends (comma list of onnxruntime-fp32, onnxruntime-int8), "
        "or 'none'",
    )
    bench.add_argument("--peers", action=argparse.BooleanOptionalAction, default=True, help="GG-CNN, GR-ConvNet")
    bench.add_argument("--weights", default=None, help="AE-GDN checkpoint (default: the shipped one, if present)")
    bench.add_argument("--seed", type=int, default=0, help="seed of the scenes and random networks")
    bench.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="progress bar")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.set_defaults(handler=_benchmark)

    from aegdn_core import cli_tasks

    cli_tasks.register(commands)
    return parser


def _request_benchmark_wait(argv: Sequence[str]) -> None:
    """Apply ``benchmark --omp-wait`` now: building the full parser imports torch, which starts OpenMP."""
    early = argparse.ArgumentParser(add_help=False)
    early.add_argument("command", nargs="?")
    early.add_argument("--omp-wait", default=BENCHMARK_OMP_WAIT)
    known, _ = early.parse_known_args(argv)
    if known.command == "benchmark" and known.omp_wait in WAIT_POLICIES:
        request_openmp_wait(known.omp_wait)  # a refusal is reported by the command itself


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``aegdn`` console script."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    _request_benchmark_wait(arguments)
    args = build_parser().parse_args(arguments)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")
    handler: Handler = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
