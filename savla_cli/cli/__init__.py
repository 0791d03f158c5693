"""`savla` command line: the stages in pipeline order, then the store commands.

`main()` turns a UserError (and click's usage errors) into one line on stderr and exit code 2.
"""

from __future__ import annotations

import importlib
import sys

import typer
from rich.text import Text

try:  # typer >= 0.20 vendors its own click; its exceptions are not click's
    from typer._click import exceptions as click_exc
except ImportError:  # pragma: no cover - older typer
    from click import exceptions as click_exc
from savla_cli.cli.app import app, err
from savla_cli.infra.errors import UserError
from savla_cli.infra.threads import start_load

# Command modules in the order `savla --help` lists them: the pipeline, then the store.
COMMAND_MODULES = (
    "quickstart",
    "plan",
    "collect",
    "demos",
    "features",
    "canon",
    "head",
    "evaluate",
    "probe",
    "report",
    "store_cmds",
)
for _m in COMMAND_MODULES:
    importlib.import_module(f"savla_cli.cli.{_m}")


def _error(message: str) -> Text:
    """'error: MESSAGE', the word in red and the message as it is (no markup parsed)."""
    return Text.assemble(("error:", "red"), f" {message}")


def main(argv: list[str] | None = None) -> None:
    start_load()  # before any work of ours enters the load average (savla_cli.infra.threads)
    command = typer_command()
    try:
        rc = command.main(args=argv, prog_name="savla", standalone_mode=False)
        if isinstance(rc, int) and rc != 0:  # click returns typer.Exit's code in this mode
            sys.exit(rc)
    except UserError as e:
        err.print(_error(e.message), highlight=False, soft_wrap=True)
        sys.exit(2)
    except click_exc.NoArgsIsHelpError as e:
        typer.echo(e.ctx.get_help())
        sys.exit(0)
    except click_exc.UsageError as e:
        hint = f" (see 'savla {e.ctx.info_name} --help')" if e.ctx and e.ctx.parent else " (see 'savla --help')"
        err.print(_error(f"{e.format_message()}{hint}"), highlight=False, soft_wrap=True)
        sys.exit(2)
    except typer.Abort:
        err.print("aborted")
        sys.exit(130)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except click_exc.ClickException as e:
        err.print(_error(e.format_message()), highlight=False, soft_wrap=True)
        sys.exit(2)


def typer_command():
    import typer.main

    return typer.main.get_command(app)
