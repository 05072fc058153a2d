"""The command line's shape (deploy/cli.py): no abbreviations, --version, examples that parse, the scenario given
one way everywhere, endpoints checked in one line, the router probe."""

from __future__ import annotations

import argparse
import shlex
import socket
import time
from pathlib import Path

import pytest

from deploy.cli import (
    ROUTER_WAIT_S,
    EndpointError,
    _subparsers,
    build_parser,
    check_endpoint,
    main,
    render_argv,
    shipped_scenario,
    wait_for_router,
)

ROOT = Path(__file__).resolve().parents[2]
#: Subcommands that must show examples (a component's new subcommand adds its own epilog or an EXAMPLES entry).
KNOWN = ("router", "blackboard", "up", "scenario", "scenario generate", "scenario check", "scenario schema",
         "scenario put", "plant", "machine", "robot", "order", "run", "report", "record", "replay", "view",
         "secure", "secure init", "secure add-host", "secure acl", "host")


def _parsers() -> dict[str, argparse.ArgumentParser]:
    out: dict[str, argparse.ArgumentParser] = {}

    def walk(p: argparse.ArgumentParser, path: str) -> None:
        out[path] = p
        for name, child in _subparsers(p).items():
            walk(child, f"{path} {name}".strip())

    walk(build_parser(), "")
    return out


def _example_lines(epilog: str) -> list[list[str]]:
    lines = []
    for ln in epilog.splitlines()[1:]:
        cmd = ln.split("#", 1)[0].strip().replace("ROUTER", "127.0.0.1")
        if cmd and not cmd.endswith("--help"):
            lines.append(shlex.split(cmd)[1:])
    return lines


def test_every_help_shows_examples_and_every_example_parses() -> None:
    parsers = _parsers()
    for path in KNOWN:
        assert path in parsers, f"no subcommand {path!r}"
        epilog = parsers[path].epilog
        assert epilog and "examples:" in epilog, f"`microfab {path} --help` shows no examples"
        assert f"microfab {path}".strip() in epilog, epilog
    parser = build_parser()
    n = 0
    for p in parsers.values():
        for argv in _example_lines(p.epilog or ""):
            if argv[:1] == ["render"]:
                from plant.render import _parse_args

                _parse_args(render_argv(argv[1:]))
            else:
                parser.parse_args(argv)
            n += 1
    assert n >= 30


@pytest.mark.parametrize("argv", [
    ["run", "--realtim"],
    ["run", "--max-sim", "5"],
    ["scenario", "generate", "--robots", "2", "--machines", "2", "--orders", "2", "--see", "1"],
    ["robot", "--id", "R1", "--conn", "tcp/127.0.0.1:7447"],
    ["plant", "--scen", "x.toml"],
])
def test_abbreviated_flags_are_refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2
    assert "unrecognized arguments" in capsys.readouterr().err


def test_render_refuses_abbreviations_too() -> None:
    from plant.render import _parse_args

    with pytest.raises(SystemExit):
        _parse_args(["scenarios/paper.toml", "--ou", "x"])
    assert _parse_args(render_argv(["--scenario", "s.toml", "--out", "x"])).scenario == Path("s.toml")
    assert _parse_args(render_argv(["--out", "x", "--scenario=s.toml"])).scenario == Path("s.toml")


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("microfab ") and out.split()[1][0].isdigit(), out


def test_the_scenario_is_given_with_scenario_everywhere() -> None:
    parser = build_parser()
    for cmd in (["plant"], ["robot", "--id", "R1"], ["machine", "--id", "M1"], ["order", "--id", "O1"],
                ["scenario", "check"], ["scenario", "put"], ["run"]):
        args = parser.parse_args([*cmd, "--scenario", "x.toml"])
        assert Path("x.toml") in (getattr(args, "scenario", None), getattr(args, "scenario_flag", None)), cmd
    # run keeps its positional SCENARIO; --scenario is the same
    assert main(["run", "a.toml", "--scenario", "b.toml"]) == 2


def test_scenario_check_defaults_to_the_shipped_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert shipped_scenario().is_file()
    assert main(["scenario", "check"]) == 0
    assert "paper.toml: ok" in capsys.readouterr().out
    assert main(["scenario", "check", "--scenario", str(ROOT / "scenarios" / "cell.toml")]) == 0
    assert main(["scenario", "check", "a.toml", "--scenario", "b.toml"]) == 2
    assert "two scenarios given" in capsys.readouterr().err


@pytest.mark.parametrize(("endpoint", "expected"), [
    ("tcp/127.0.0.1:7447", ("tcp", "127.0.0.1", 7447)),
    ("tls/router.example:7448", ("tls", "router.example", 7448)),
    ("tcp/[::1]:7447", ("tcp", "::1", 7447)),
    ("udp/10.0.0.1:7447#iface=eth0", ("udp", "10.0.0.1", 7447)),
    ("unixsock-stream//tmp/zenoh.sock", ("unixsock-stream", "/tmp/zenoh.sock", None)),
])
def test_good_endpoints(endpoint: str, expected: tuple[str, str, int | None]) -> None:
    assert check_endpoint(endpoint) == expected


@pytest.mark.parametrize(("endpoint", "says"), [
    ("127.0.0.1:7447", "did you mean tcp/127.0.0.1:7447?"),
    ("tpc/127.0.0.1:7447", "unknown protocol 'tpc'"),
    ("tcp/127.0.0.1", "needs HOST:PORT"),
    ("tcp/127.0.0.1:99999", "port 0-65535"),
    ("", "expected PROTOCOL/HOST:PORT"),
])
def test_bad_endpoints_are_one_line(endpoint: str, says: str) -> None:
    with pytest.raises(EndpointError) as exc:
        check_endpoint(endpoint)
    assert says in str(exc.value) and "\n" not in str(exc.value)


def test_a_bad_endpoint_exits_2_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["robot", "--id", "R1", "--connect", "127.0.0.1:7447", "--scenario", "scenarios/paper.toml"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err == ("microfab robot: invalid endpoint '127.0.0.1:7447': expected PROTOCOL/HOST:PORT, e.g. "
                   "tcp/127.0.0.1:7447 (did you mean tcp/127.0.0.1:7447?)")


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_wait_for_router_finds_a_listener_and_gives_up_on_a_closed_port() -> None:
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        ep = f"tcp/127.0.0.1:{srv.getsockname()[1]}"
        closed = f"tcp/127.0.0.1:{_closed_port()}"
        assert wait_for_router([closed, ep], wait_s=2.0) == ep
    t0 = time.monotonic()
    assert wait_for_router([closed], wait_s=0.6) is None
    assert 0.6 <= time.monotonic() - t0 < 5.0
    assert ROUTER_WAIT_S > 0


def test_no_router_is_exit_1_naming_the_endpoint(capsys: pytest.CaptureFixture[str]) -> None:
    ep = f"tcp/127.0.0.1:{_closed_port()}"
    code = main(["record", "--connect", ep, "--out", "x.mcap", "--router-wait-s", "0.3"])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert err == (f"microfab record: no zenoh router at {ep} (nothing answered within 0.3 s): start one with "
                   f"`microfab router --listen {ep}`")
