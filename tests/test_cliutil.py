"""ivfc_tools.cliutil: comma-list options and one-line IvfcError messages for commands run on their own."""
import click
from click.testing import CliRunner

from ivfc_tools.cliutil import Command, Group, comma_list_option
from ivfc_tools.errors import IvfcError


def _cmd(canonical):
    @click.command(cls=Command)
    @comma_list_option("--maps", choices=("nocs", "ivfc", "ball"), what="map", default=("nocs", "ivfc"),
                       canonical=canonical)
    def cmd(maps):
        click.echo(repr(maps))

    return cmd


def test_comma_list_order_default_and_errors():
    run = CliRunner().invoke
    assert run(_cmd(False), []).output.strip() == "('nocs', 'ivfc')"
    assert run(_cmd(False), ["--maps", " ball, nocs,ball,"]).output.strip() == "('ball', 'nocs')"
    assert run(_cmd(True), ["--maps", "ball,nocs"]).output.strip() == "('nocs', 'ball')"
    for bad, needle in (("nocs,foo", "unknown map 'foo'"), (",", "unknown map ','")):
        r = run(_cmd(False), ["--maps", bad])
        assert r.exit_code == 1 and r.output.strip().splitlines() == [
            f"Error: --maps: {needle}; expected a comma list of nocs, ivfc, ball"]


def test_ivfc_errors_become_one_line():
    @click.group(cls=Group)
    def grp():
        pass

    @grp.command()
    def sub():
        raise IvfcError("/data/x.png: truncated\n  image")

    r = CliRunner().invoke(grp, ["sub"])
    assert r.exit_code == 1 and r.output == "Error: /data/x.png: truncated image\n"
