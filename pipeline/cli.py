"""The `pipeline` console script: one subcommand per working stage (see `commands.py`).

This module stays light on purpose: the script installs its signal handling before the
stages' modules (torch, MuJoCo, LeRobot: seconds to load) are imported, so a Ctrl-C or
SIGTERM at any instant ends with one line and the right exit status, never a traceback.
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> None:
    """Run the subcommand `argv` names (default: the command line)."""
    from pipeline.commands import main as run

    run(argv)


def entry() -> None:
    """The console script: user errors (bad names, missing or corrupt files, a used output
    folder) end with one line on stderr and exit status 2, not a traceback. Set
    PIPELINE_DEBUG=1 for the traceback."""
    import os
    import sys

    from pipeline.interrupt import Interrupted, SignalExit, raise_on_sigterm

    raise_on_sigterm()
    try:
        from pipeline.distill.dataset import DatasetError
        from pipeline.teacher.checkpoint import CheckpointError

        main()
    except Interrupted as e:  # a long run stopped by a signal, its state saved
        print(f"pipeline: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except SignalExit as e:  # SIGTERM outside a resumable loop, or a second signal
        if os.environ.get("PIPELINE_DEBUG"):
            raise
        print(f"pipeline: {e}: stopped", file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:  # a second Ctrl-C, or one outside a resumable loop
        if os.environ.get("PIPELINE_DEBUG"):
            raise
        print("pipeline: interrupted", file=sys.stderr)
        sys.exit(130)
    except (ValueError, FileExistsError, FileNotFoundError, CheckpointError, DatasetError) as e:
        if os.environ.get("PIPELINE_DEBUG"):
            raise
        print(f"pipeline: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    entry()
