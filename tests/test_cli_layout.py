"""The ``flock`` parser as the packages assemble it (in-process, no subprocess): the internal
commands hidden but working, groups another package joins, and help texts that say what the
command does."""

from __future__ import annotations

import contextlib
import io

import pytest

from deploy.cli import build_parser, subcommands

INTERNAL = ("run-admin", "run-camera")


def _help(parser, *argv) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        parser.parse_args([*argv, "--help"])
    return out.getvalue()


def test_internal_commands_are_hidden_from_help_and_from_the_choices():
    parser = build_parser()
    text = _help(parser)
    assert "run " in text and "replay" in text  # the public ones are listed
    for name in INTERNAL:
        assert name not in text
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit):
        parser.parse_args(["bogus"])
    assert "invalid choice: 'bogus'" in err.getvalue() and "'replay'" in err.getvalue()
    for name in INTERNAL:
        assert name not in err.getvalue()


def test_internal_commands_still_parse_and_keep_their_handlers():
    parser = build_parser()
    args = parser.parse_args(["run-admin", "folder", "--world-control", "tcp://a:1", "--camera", "tcp://a:2"])
    assert args.handler.__name__ == "_run_admin" and str(args.folder) == "folder"
    args = parser.parse_args(["run-camera", "folder"])
    assert args.handler.__name__ == "_run_camera"
    assert "administrator process of a run folder" in _help(parser, "run-admin")


def test_admin_bench_joins_the_admin_group_with_its_flags():
    parser = build_parser()
    args = parser.parse_args(["admin", "bench", "--quick", "--json", "--seed", "3"])
    assert args.handler.__module__ == "deploy.bench.commands"
    assert (args.quick, args.json, args.seed, args.frames, args.repeats) == (True, True, 3, 10, 200)
    listed = _help(parser, "admin")
    assert all(name in listed for name in ("detect", "palette", "bench"))
    args = parser.parse_args(["loop", "scale", "--robots", "4"])
    assert args.handler.__module__ == "deploy.bench.commands" and args.robots == 4


def test_subcommands_refuses_a_group_not_registered():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert subcommands(sub, "loop").choices.keys() >= {"admin", "bench", "scale"}
    with pytest.raises(LookupError, match="flock nope: not registered"):
        subcommands(sub, "nope")
    with pytest.raises(LookupError, match="flock run has no subcommands"):
        subcommands(sub, "run")


def test_flock_loop_says_it_runs_vision():
    text = _help(build_parser())
    line = " ".join(text.split("    loop", 1)[1].split("\n    faults", 1)[0].split())
    assert "without vision" not in line and "vision" in line
