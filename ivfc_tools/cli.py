"""The ``ivfc`` command: one click group, a subcommand per stage.

Each stage owns its commands in ``ivfc_tools/<stage>/cli.py`` (a click command or group named in
``_COMMANDS``); this module only names them and imports a stage when its command runs (or for ``--help``), so
``ivfc render`` does not import torch and a render worker process starts without the training stack.
"""
from __future__ import annotations

import importlib

import click

from . import __version__
from .errors import IvfcError, one_line
from .extras import MissingExtra, install_hint, missing_extra, missing_message

# command name -> (module, attribute), in pipeline order.
_COMMANDS = {
    "synth": ("ivfc_tools.synth.cli", "synth"),
    "build-prior": ("ivfc_tools.prior.cli", "build_prior"),
    "datasets": ("ivfc_tools.datasets.cli", "datasets"),
    "render": ("ivfc_tools.render.cli", "render"),
    "inspect": ("ivfc_tools.render.cli", "inspect"),
    "preview": ("ivfc_tools.render.cli", "preview"),
    "export": ("ivfc_tools.render.cli", "export"),
    "train": ("ivfc_tools.train.cli", "train"),
    "eval": ("ivfc_tools.train.cli", "eval_"),
    "experiment": ("ivfc_tools.train.cli", "experiment"),
    "demo": ("ivfc_tools.demo", "demo"),
}


class _LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx) -> list[str]:
        return sorted(_COMMANDS)

    def get_command(self, ctx, name: str):
        if name not in _COMMANDS:
            return None
        module, attr = _COMMANDS[name]
        try:
            return getattr(importlib.import_module(module), attr)
        except ModuleNotFoundError as e:
            if missing_extra(e) is None:
                raise
            return _unavailable(name, e.name.split(".")[0])

    def invoke(self, ctx):
        """Run the subcommand; any :class:`IvfcError` becomes a one-line message and exit status 1."""
        try:
            return super().invoke(ctx)
        except IvfcError as e:
            raise click.ClickException(one_line(e)) from None


def _unavailable(name: str, module: str) -> click.Command:
    """Stand-in for a command whose optional dependency ``module`` is missing: listed, helped, fails in one line."""
    message = missing_message(module, f"ivfc {name}")

    def fail(args) -> None:
        raise MissingExtra(message)

    return click.Command(name, callback=fail, help=message, short_help=f"(not installed: {install_hint(module)})",
                         params=[click.Argument(["args"], nargs=-1, type=click.UNPROCESSED)],
                         context_settings={"ignore_unknown_options": True})


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ivfc")
def main() -> None:
    """ivfc: NOCS, IVFC and Ball maps for GIVEPose-style category-level pose estimation."""


if __name__ == "__main__":
    main()
