"""The ``ivfc`` command: one click group, a subcommand per stage.

Each stage owns its commands in ``ivfc_tools/<stage>/cli.py`` (a click command or group named in
``_COMMANDS``); this module only assembles them, so ``ivfc --help`` lists exactly what is implemented.
"""
from __future__ import annotations

import importlib

import click

from . import __version__

# (module, attribute) of every subcommand, in pipeline order.
_COMMANDS = [
    ("ivfc_tools.synth.cli", "synth"),
    ("ivfc_tools.prior.cli", "build_prior"),
    ("ivfc_tools.render.datasets.cli", "datasets"),
    ("ivfc_tools.render.cli", "render"),
    ("ivfc_tools.render.cli", "inspect"),
    ("ivfc_tools.render.cli", "preview"),
    ("ivfc_tools.render.cli", "export"),
    ("ivfc_tools.train.cli", "train"),
    ("ivfc_tools.train.cli", "eval_"),
    ("ivfc_tools.train.cli", "experiment"),
    ("ivfc_tools.demo", "demo"),
]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ivfc")
def main() -> None:
    """ivfc: NOCS, IVFC and Ball maps for GIVEPose-style category-level pose estimation."""


def _register() -> None:
    for module, attr in _COMMANDS:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:  # a stage not built yet: its command is simply absent
            if e.name == module:
                continue
            raise
        cmd = getattr(mod, attr, None)
        if cmd is not None:
            main.add_command(cmd)


_register()

if __name__ == "__main__":
    main()
