"""Root of the ``capstan`` command line; subcommands are loaded on first use (LAZY_COMMANDS)."""

from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass
from typing import Any

import typer
import typer.main
from typer._click import core as click_core
from typer._click import exceptions as click_exceptions
from typer._click import formatting as click_formatting
from typer._click.utils import make_default_short_help
from typer.core import TyperGroup


@dataclass(frozen=True)
class LazyCommand:
    """A subcommand known by name and help line; its module is imported only when it runs
    (or its own --help is asked for), so `capstan --help` and a bad argument do not pay for
    numpy, numba, pydantic or httpx."""

    module: str
    summary: str
    """The command's docstring up to its first blank line; tests compare the two."""

    def load(self, name: str) -> click_core.Command:
        mod = importlib.import_module(self.module)
        sub = typer.Typer(rich_markup_mode=None, pretty_exceptions_enable=False)
        register = getattr(mod, "register", None)
        if register is not None:
            register(sub)
        else:
            sub.command(name=name)(getattr(mod, f"{name}_command"))
        group = typer.main.get_group(sub)
        cmd = group.commands.get(name)
        if cmd is None:
            raise LookupError(f"{self.module} does not register a {name!r} command")
        return cmd


LAZY_COMMANDS: dict[str, LazyCommand] = {
    "evaluate": LazyCommand(
        "services.cli.evaluate",
        "Evaluate the shaft-to-tissue force model on a path; print the result as JSON.",
    ),
    "plan": LazyCommand(
        "services.cli.plan",
        "Plan a needle path for SCENE.json and write every improved solution to --out.",
    ),
    "export": LazyCommand(
        "services.cli.export",
        "Write a plan's best (or --solution N) solution in --format to a file.",
    ),
    "serve": LazyCommand(
        "services.cli.serve",
        "Run Redis (embedded unless REDIS_URL is set), the planning API, the fitting API and "
        "one worker. Prints one line per service; stops cleanly on Ctrl-C / SIGTERM.",
    ),
    "demo": LazyCommand(
        "services.cli.serve",
        "Start the stack (as `capstan serve`), plan the bundled example through the HTTP API "
        "with the force objective and with the length objective, print the improving costs, "
        "stop.",
    ),
    "submit": LazyCommand(
        "services.cli.client",
        "Submit a planning problem; prints the new plan's ID (text) or the plan (json).",
    ),
    "watch": LazyCommand(
        "services.cli.client",
        "Follow a plan's events until it ends: one line per event (status, progress, "
        "solution). Exits 0 if the plan succeeded, 1 if it ended otherwise.",
    ),
    "get": LazyCommand(
        "services.cli.client",
        "Print a plan (status, timestamps, best costs) or, with --best, its best solution.",
    ),
    "synth": LazyCommand(
        "services.cli.synth",
        "Simulate needle-robot runs from known parameters and write them as a dataset.",
    ),
    "fit": LazyCommand(
        "services.cli.fit",
        "Fit the friction model to a dataset; print residuals, parameters and tau_D.",
    ),
    "phantom": LazyCommand(
        "services.cli.phantom",
        "Generate a thorax phantom with a percutaneous and a transbronchial scene.",
    ),
    "keys": LazyCommand(
        "services.cli.keys", "Create, revoke and list API keys (Redis of REDIS_URL)."
    ),
}


class OneLineErrorGroup(TyperGroup):
    """Report usage errors (bad option, missing argument) as one ``Error: ...`` line, and
    load subcommands on first use (:class:`LazyCommand`).

    Other tools call this CLI; a single line on stderr is easier to relay than click's
    usage block. (typer 0.29 vendors click as ``typer._click``; pinned in pyproject.)
    """

    def list_commands(self, ctx: click_core.Context) -> list[str]:
        return [*self.commands, *(n for n in LAZY_COMMANDS if n not in self.commands)]

    def get_command(self, ctx: click_core.Context, cmd_name: str) -> click_core.Command | None:
        if cmd_name not in self.commands and cmd_name in LAZY_COMMANDS:
            self.commands[cmd_name] = LAZY_COMMANDS[cmd_name].load(cmd_name)
        return self.commands.get(cmd_name)

    def format_commands(
        self, ctx: click_core.Context, formatter: click_formatting.HelpFormatter
    ) -> None:
        names = self.list_commands(ctx)
        limit = formatter.width - 6 - max(len(n) for n in names)
        rows = []
        for name in names:
            loaded = self.commands.get(name)
            if loaded is not None:
                rows.append((name, loaded.get_short_help_str(limit)))
            else:
                rows.append((name, make_default_short_help(LAZY_COMMANDS[name].summary, limit)))
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def make_context(
        self,
        info_name: str | None,
        args: list[str],
        parent: click_core.Context | None = None,
        **extra: Any,
    ) -> click_core.Context:
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click_exceptions.NoArgsIsHelpError:
            raise
        except click_exceptions.UsageError as exc:
            raise _one_line(exc) from None

    def invoke(self, ctx: click_core.Context) -> Any:
        try:
            return super().invoke(ctx)
        except click_exceptions.NoArgsIsHelpError:
            raise
        except click_exceptions.UsageError as exc:
            raise _one_line(exc) from None
        except Exception as exc:
            # A bad setting is refused like a bad argument. Looked up, not imported: a
            # command that never read the settings cannot have raised their error, and
            # importing them (pydantic) here would slow every command down.
            settings = sys.modules.get("services.settings")
            if settings is not None and isinstance(exc, settings.SettingsError):
                settings.exit_on_bad_settings(exc)
            raise


def _one_line(exc: click_exceptions.UsageError) -> click_exceptions.ClickException:
    plain = click_exceptions.ClickException(exc.format_message())
    plain.exit_code = exc.exit_code  # keep click's usage-error status (2)
    return plain


app = typer.Typer(
    name="capstan",
    cls=OneLineErrorGroup,
    no_args_is_help=True,
    rich_markup_mode=None,
    pretty_exceptions_enable=False,
    add_completion=True,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Capstan: force-aware steerable-needle planning.",
)


def _print_version(value: bool) -> None:
    if value:
        from services.version import capstan_version

        typer.echo(f"capstan {capstan_version()}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False,
        "--version",
        callback=_print_version,
        is_eager=True,
        help="Print the version and exit.",
    ),
) -> None:
    """Capstan: force-aware steerable-needle planning."""


# Subcommands live in their own modules, listed in LAZY_COMMANDS and imported on first use.

if __name__ == "__main__":
    app()
