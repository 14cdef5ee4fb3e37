"""`python -m tools.bench NAME [--json]`: run one benchmark and print its figures.

Each benchmark is a module `tools.bench.NAME` with `run(as_json: bool, argv: list[str]) -> dict`;
this entry point only dispatches, so benchmarks stay independent of each other. That is why they
parse their options with argparse rather than typer: each takes the rest of the command line
from this dispatcher as a plain list, with no shared app to register on, and the children some of
them spawn (tools.bench.bus) are process mains, which parse with argparse (swarm_runtime.node says
why).
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys

import tools.bench as bench_pkg
from swarm_runtime.threads import single_threaded_blas


def available() -> list[str]:
    return sorted(
        m.name for m in pkgutil.iter_modules(bench_pkg.__path__) if not m.name.startswith("_")
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench")
    parser.add_argument("name", choices=available())
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args, rest = parser.parse_known_args(argv)
    single_threaded_blas()  # figures of a single-threaded runtime, whatever the BLAS
    module = importlib.import_module(f"tools.bench.{args.name}")
    result = module.run(as_json=args.json, argv=rest)
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
