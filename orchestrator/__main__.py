"""``python -m orchestrator`` is the ``formation`` command (its console script calls :func:`main`)."""
import sys


def main() -> int:
    """Handle SIGINT and SIGTERM before the slow imports (a Ctrl-C during them ends quietly,
    status 130), then run :func:`orchestrator.cli.main`."""
    from . import signals

    signals.install(signals.RAISE)
    try:
        from .cli import main as run_command
    except signals.Interrupted as exc:
        print(f"formation: {exc}", file=sys.stderr)
        return exc.exit_status
    return run_command()


if __name__ == "__main__":
    sys.exit(main())
