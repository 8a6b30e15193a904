"""Click helpers shared by the stage commands: comma-list options, and IvfcError as a one-line message.

``ivfc`` (``ivfc_tools.cli``) turns an :class:`~ivfc_tools.errors.IvfcError` into a one-line message for every
subcommand; :class:`Command` / :class:`Group` do the same for a stage command invoked on its own (tests,
``python -m``), so no command needs its own try/except for them.
"""
from __future__ import annotations

import click

from .errors import IvfcError, one_line


def _one_line_errors(invoke):
    def run(self, ctx):
        try:
            return invoke(self, ctx)
        except IvfcError as e:
            raise click.ClickException(one_line(e)) from None

    return run


class Command(click.Command):
    """A click command whose :class:`IvfcError` s end it with a one-line message and exit status 1."""

    invoke = _one_line_errors(click.Command.invoke)


class Group(click.Group):
    """A click group whose subcommands' :class:`IvfcError` s end them with a one-line message and exit 1."""

    command_class = Command
    invoke = _one_line_errors(click.Group.invoke)


class CommaList(click.ParamType):
    """``a,b,c`` -> a tuple of names, each one of ``choices``; ``canonical``: in the order of ``choices``
    (else as given, duplicates dropped). An empty or unknown name is a one-line error naming the option."""

    name = "list"

    def __init__(self, choices, what: str, canonical: bool = False):
        self.choices, self.what, self.canonical = tuple(choices), what, canonical

    def get_metavar(self, param, ctx=None) -> str:
        return ",".join(self.choices)

    def convert(self, value, param, ctx) -> tuple[str, ...]:
        if isinstance(value, tuple):
            return value
        names = tuple(dict.fromkeys(x.strip() for x in str(value).split(",") if x.strip()))
        bad = [x for x in names if x not in self.choices]
        if bad or not names:
            opt = f"{param.opts[0]}: " if param is not None and param.opts else ""
            raise click.ClickException(f"{opt}unknown {self.what} {bad[0] if bad else value!r}; expected a comma "
                                       f"list of {', '.join(self.choices)}")
        return tuple(x for x in self.choices if x in names) if self.canonical else names


def comma_list_option(*decls, choices, what: str, default=None, canonical: bool = False, **kw):
    """``click.option`` of a :class:`CommaList`; ``default``: a tuple of names (shown as ``a,b``)."""
    if default is not None and not isinstance(default, str):
        default = ",".join(default)
    return click.option(*decls, type=CommaList(choices, what, canonical), default=default, **kw)
