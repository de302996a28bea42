"""Root of the ``capstan`` command line; subcommands register themselves below."""

from __future__ import annotations

from typing import Any

import typer
from typer._click import core as click_core
from typer._click import exceptions as click_exceptions
from typer.core import TyperGroup


class OneLineErrorGroup(TyperGroup):
    """Report usage errors (bad option, missing argument) as one ``Error: ...`` line.

    Other tools call this CLI; a single line on stderr is easier to relay than click's
    usage block. (typer 0.29 vendors click as ``typer._click``; pinned in pyproject.)
    """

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


# Subcommands live in their own modules; each module is imported only here.
from services.cli import client, evaluate, export, fit, keys, phantom, plan, serve, synth  # noqa: E402

app.command(name="evaluate")(evaluate.evaluate_command)
app.command(name="plan")(plan.plan_command)
app.command(name="export")(export.export_command)
serve.register(app)  # serve, demo
keys.register(app)  # keys create/revoke/list
client.register(app)  # submit, watch, get (over HTTP)
app.command(name="synth")(synth.synth_command)
app.command(name="fit")(fit.fit_command)
app.command(name="phantom")(phantom.phantom_command)

if __name__ == "__main__":
    app()
