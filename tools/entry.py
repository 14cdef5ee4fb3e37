"""The `swarm` command (`python -m tools.entry`). `swarm analyze LOG [--json]` runs without the
Typer app (tools.analyze_command.direct); every other command line goes to tools.cli's app."""

from __future__ import annotations

import sys


def main() -> None:
    from swarm_runtime.threads import single_threaded_blas
    from tools.analyze_command import direct

    single_threaded_blas()
    code = direct(sys.argv[1:])  # the one hot command, parsed by hand
    if code is not None:
        sys.exit(code)
    from tools.cli import app

    app()


if __name__ == "__main__":
    main()
