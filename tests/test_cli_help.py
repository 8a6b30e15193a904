"""Every option of every ``ivfc`` command and subcommand has help text; the CLI conventions (``--quiet``,
``--json``, ``--workers auto|N``, ``--cache-dir`` with its hidden old spellings, progress bars) hold everywhere."""
import click
import pytest
from click.testing import CliRunner

from ivfc_tools import cliutil
from ivfc_tools.cli import main

LONG = {("synth",), ("build-prior",), ("datasets", "check"), ("datasets", "labels"), ("render",), ("export",),
        ("train",), ("eval",), ("experiment", "oracle")}


def _walk(cmd, path=()):
    """(path, command) of ``cmd`` and all its subcommands."""
    yield path, cmd
    if isinstance(cmd, click.Group):
        ctx = click.Context(cmd)
        for name in cmd.list_commands(ctx):
            yield from _walk(cmd.get_command(ctx, name), path + (name,))


def _commands():
    """Everything that runs: commands, and groups that run themselves too (``ivfc render`` beside ``finalize``)."""
    return [(p, c) for p, c in _walk(main) if not isinstance(c, click.Group) or c.invoke_without_command]


def test_walk_finds_every_command():
    names = {p for p, _ in _commands()}
    assert LONG <= names and {("inspect",), ("preview",), ("demo",)} <= names
    assert len(names) >= 12


def test_every_option_has_help():
    missing = [f"ivfc {' '.join(p)} {o.opts[0]}" for p, c in _walk(main) for o in c.params
               if isinstance(o, click.Option) and not (o.help or "").strip()]
    assert missing == []


def test_help_renders_for_every_command():
    for p, _ in _walk(main):
        r = CliRunner().invoke(main, [*p, "--help"])
        assert r.exit_code == 0, (p, r.output)
        assert "Usage: " in r.output
    r = CliRunner().invoke(main, ["experiment", "--help"])
    assert "Pose head alone on GT NOCS vs IVFC vs Ball maps (paper Fig. 4)." in " ".join(r.output.split())


@pytest.mark.parametrize("path", sorted(LONG))
def test_long_commands_have_quiet_json_and_workers_convention(path):
    cmd = dict(_commands())[path]
    opts = {o.name: o for o in cmd.params if isinstance(o, click.Option)}
    assert opts["quiet"].is_flag and opts["as_json"].is_flag and "--json" in opts["as_json"].opts
    if "workers" in opts:
        assert isinstance(opts["workers"].type, cliutil.Workers) and opts["workers"].default == "auto"


def test_cache_dir_is_the_one_name_and_old_spellings_are_hidden():
    cmds = dict(_commands())
    for path in (("datasets", "check"), ("datasets", "labels"), ("render",), ("export",)):
        o = next(o for o in cmds[path].params if o.name == "cache_dir")
        assert o.opts[0] == "--cache-dir"
        shown = o.get_help_record(click.Context(cmds[path]))[0]
        assert shown.startswith("--cache-dir") and "--cache " not in shown + " " and "--out" not in shown
    # the old spellings still parse
    ctx = click.Context(cmds[("datasets", "check")])
    assert cmds[("datasets", "check")].make_context(
        "check", ["--dataset", "real275", "--root", "/r", "--cache", "/c"]).params["cache_dir"].as_posix() == "/c"
    assert cmds[("datasets", "labels")].make_context(
        "labels", ["--dataset", "real275", "--root", "/r", "--split", "train", "--out", "/c"]
    ).params["cache_dir"].as_posix() == "/c"
    del ctx


def test_workers_type_and_resolution():
    w = cliutil.Workers(minimum=1)
    assert w.convert("auto", None, None) == "auto" and w.convert("3", None, None) == 3
    for bad in ("0", "-1", "two"):
        with pytest.raises(click.BadParameter, match="expected 'auto' or an integer >= 1"):
            w.convert(bad, None, None)
    assert cliutil.Workers(minimum=0).convert("0", None, None) == 0
    assert cliutil.resolve_workers(5) == 5 and cliutil.resolve_workers("auto", 0) == 0
    assert cliutil.resolve_workers("auto", None) is None and cliutil.resolve_workers(0, None) == 0
    assert 1 <= cliutil.resolve_workers("auto") <= cliutil.AUTO_WORKERS_MAX


def test_progress_bars_follow_tty_env_and_quiet(monkeypatch):
    class Tty:
        def __init__(self, tty):
            self.tty = tty

        def isatty(self):
            return self.tty

    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    monkeypatch.delenv("IVFC_PROGRESS", raising=False)
    monkeypatch.setattr("sys.stderr", Tty(False))
    assert cliutil.progress_enabled() is False
    monkeypatch.setenv("IVFC_PROGRESS", "1")
    assert cliutil.progress_enabled() is True and cliutil.progress_enabled(quiet=True) is False
    monkeypatch.setenv("TQDM_DISABLE", "1")
    assert cliutil.progress_enabled() is False
    monkeypatch.delenv("IVFC_PROGRESS")
    monkeypatch.delenv("TQDM_DISABLE")
    monkeypatch.setattr("sys.stderr", Tty(True))
    assert cliutil.progress_enabled() is True
    monkeypatch.setenv("TQDM_DISABLE", "0")
    assert cliutil.progress_enabled() is True
    monkeypatch.setenv("IVFC_PROGRESS", "0")
    assert cliutil.progress_enabled() is False


def test_bad_scale_is_one_line_and_lists_choices():
    r = CliRunner().invoke(main, ["synth", "--out", "/nonexistent/x", "--scale", "huge"])
    assert r.exit_code == 1
    assert r.output.strip() == "Error: --scale: unknown scale 'huge'; expected one of tiny, small, full"
    assert "[tiny|small|full]" in CliRunner().invoke(main, ["synth", "--help"]).output
