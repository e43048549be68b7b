"""The Typer app and the one place that turns errors into messages and exit codes.

Exit codes: 0 ok, 1 findings reached --fail-on in a report-only run, 2 usage or input error.
Heavy modules (numpy, h5py) are imported inside the commands, so --help stays fast.
"""

from __future__ import annotations

import os
import sys

import typer
from typer.core import TyperGroup

from democli import __version__


class _Group(TyperGroup):
    """Every subcommand runs through here: DemocliError becomes 'Error: ...' and its exit code.
    Commands are listed in pipeline order (cli/help.py), the others after them by name."""

    def list_commands(self, ctx):
        from democli.cli.help import ORDER

        names = super().list_commands(ctx)
        return sorted(names, key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n))

    def invoke(self, ctx):
        from democli.errors import DemocliError

        try:
            return super().invoke(ctx)
        except DemocliError as exc:
            typer.echo(f"Error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            # Caught here, before click turns it into "Aborted!" and exit 1. Every writer has
            # already rolled back (AtomicFolder and atomic_file undo on any BaseException).
            _interrupted()


INTERRUPTED = "Interrupted; nothing was written."


def _interrupted() -> None:
    """Ctrl-C: the one line, exit 130 (128 + SIGINT), no traceback, whatever was running."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C cannot interrupt the exit itself
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        pass
    typer.echo(INTERRUPTED, err=True)
    raise SystemExit(130)


app = typer.Typer(
    cls=_Group,
    name="democli",
    help="Turn raw robot demonstration recordings into training-ready datasets, reproducibly.",
    no_args_is_help=True,
    add_completion=True,  # democli --install-completion (bash, zsh, fish, PowerShell)
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
contract_app = typer.Typer(cls=_Group, help="Check and print observation-action contracts.", no_args_is_help=True)
app.add_typer(contract_app, name="contract")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"democli {__version__}")
        raise typer.Exit()


def _root_epilog() -> str:
    from democli.cli.help import ROOT_EPILOG

    return ROOT_EPILOG


@app.callback(epilog=_root_epilog())
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    pass


def _register() -> None:
    """Import every command module of this package; each adds its command to the app."""
    import importlib
    import pkgutil

    import democli.cli as package

    for module in sorted(m.name for m in pkgutil.iter_modules(package.__path__)):
        if module not in ("app", "common"):
            importlib.import_module(f"democli.cli.{module}")


_register()


def _add_epilogs() -> None:
    """Every command's --help ends with its exit codes and examples (cli/help.py)."""
    import inspect

    from democli.cli.help import epilog

    def walk(typer_app, prefix: str) -> None:
        for info in typer_app.registered_commands:
            name = info.name or info.callback.__name__.replace("_", "-")
            stage_like = "fail_on" in inspect.signature(info.callback).parameters
            if info.epilog is None:
                info.epilog = epilog(f"{prefix}{name}", stage_like)
        for group in typer_app.registered_groups:
            walk(group.typer_instance, f"{prefix}{group.name} ")

    walk(app, "")


_add_epilogs()


def main() -> None:
    """Console entry point: DemocliError becomes 'Error: ...' and its exit code, never a traceback.

    Click's standalone mode already reports its own usage errors with exit code 2.
    """
    from democli.errors import DemocliError

    try:
        app()
    except DemocliError as exc:  # raised outside a subcommand, e.g. while parsing
        typer.echo(f"Error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        _interrupted()
    except Exception as exc:
        if os.environ.get("DEMOCLI_DEBUG"):
            raise
        typer.echo(
            f"Error: internal error: {type(exc).__name__}: {exc}\n"
            "  This is a bug in democli; rerun with DEMOCLI_DEBUG=1 for the traceback and report it.",
            err=True,
        )
        sys.exit(2)
