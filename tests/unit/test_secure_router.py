"""deploy.router: the listen check, flags vs the config file, the ACL denials read from zenoh's trace lines."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest

from bus.authz import RateLimitedLog
from bus.session import zenoh_config
from deploy.cli import build_parser
from deploy.router import (
    DenialLog,
    InsecureListen,
    RouterSettings,
    check_listen,
    effective_listen,
    is_loopback_endpoint,
    router_settings_from_args,
)
from deploy.secure import init_secure
from fabcore.errors import BusError
from fabcore.scenario import load_scenario
from tests.conftest import REPO

ROUTER_JSON5 = REPO / "deploy" / "configs" / "router.json5"


def settings_of(*argv: str) -> RouterSettings:
    return router_settings_from_args(build_parser().parse_args(["router", *argv]))


def test_loopback_endpoints() -> None:
    assert is_loopback_endpoint("tcp/127.0.0.1:7447") and is_loopback_endpoint("tls/[::1]:7447")
    assert is_loopback_endpoint("tcp/localhost:7447") and is_loopback_endpoint("tcp/127.0.0.2:1#iface=lo")
    assert not is_loopback_endpoint("tcp/0.0.0.0:7447") and not is_loopback_endpoint("tcp/[::]:7447")
    assert not is_loopback_endpoint("tls/10.0.0.1:7447") and not is_loopback_endpoint("tcp/router.lan:7447")


def test_the_config_files_endpoints_are_kept_without_listen_flags() -> None:
    rs = settings_of("--zenoh-config", str(ROUTER_JSON5))
    assert rs.bus.listen == ()
    assert effective_listen(zenoh_config(rs.bus)) == ["tcp/0.0.0.0:7447"]  # the file's, not 127.0.0.1
    rs = settings_of("--zenoh-config", str(ROUTER_JSON5), "--listen", "tcp/127.0.0.1:7999")
    assert effective_listen(zenoh_config(rs.bus)) == ["tcp/127.0.0.1:7999"]  # a flag overrides the file
    assert effective_listen(zenoh_config(settings_of().bus)) == ["tcp/127.0.0.1:7447"]


def test_a_config_files_values_are_never_replaced_by_microfabs_defaults(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "router", transport: { link: { tx: { lease: 5000 } } }, '
                 'listen: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    from bus.session import BusSettings

    conf = zenoh_config(BusSettings(mode="peer", config_file=f))
    assert conf.get_json("mode") == '"router"' and conf.get_json("transport/link/tx/lease") == "5000"
    assert effective_listen(conf) == ["tcp/127.0.0.1:7999"]  # not the peer's default listen
    assert conf.get_json("transport/link/tx/keep_alive") == "4"  # the file leaves it: microfab's default
    plain = zenoh_config(BusSettings(mode="peer"))
    assert plain.get_json("mode") == '"peer"' and plain.get_json("transport/link/tx/lease") == "2000"


def test_zenohs_shared_memory_pools_are_off_unless_asked_for() -> None:
    """A 16 MB pool mapped per sending session made a 6-robot cell's robot 275 MB resident (bench/cell.py)."""
    from bus.session import BusSettings

    assert zenoh_config(BusSettings(mode="client")).get_json("transport/shared_memory/enabled") == "false"
    on = zenoh_config(BusSettings(mode="client", extra={"transport/shared_memory/enabled": "true"}))
    assert on.get_json("transport/shared_memory/enabled") == "true"


def test_non_loopback_listen_needs_secure_or_insecure(tmp_path: Path) -> None:
    rs = settings_of("--zenoh-config", str(ROUTER_JSON5))
    with pytest.raises(InsecureListen, match=r"0\.0\.0\.0"):
        check_listen(rs, zenoh_config(rs.bus))
    rs = settings_of("--zenoh-config", str(ROUTER_JSON5), "--insecure")
    assert check_listen(rs, zenoh_config(rs.bus)) == ["tcp/0.0.0.0:7447"]
    rs = settings_of("--listen", "tcp/127.0.0.1:7447")
    assert check_listen(rs, zenoh_config(rs.bus)) == ["tcp/127.0.0.1:7447"]
    init_secure(load_scenario(REPO / "scenarios" / "paper.toml"), tmp_path / "sec", hosts={"localhost": []})
    rs = settings_of("--secure", str(tmp_path / "sec"), "--listen", "tls/0.0.0.0:7447")
    assert rs.bus.secure is not None and rs.bus.secure.user == "router-localhost"
    assert check_listen(rs, zenoh_config(rs.bus)) == ["tls/0.0.0.0:7447"]
    assert settings_of("--secure", str(tmp_path / "sec")).bus.listen == ("tls/127.0.0.1:7447",)
    # The CLI exits 2 naming the endpoint, before any zenoh session opens.
    from deploy.cli import main

    assert main(["router", "--listen", "tcp/0.0.0.0:0"]) == 2


ZID = "2167884056aea086ffb90460ab923d96"
CACHING = [
    "\x1b[2m2026-12-16T13:18:37Z\x1b[0m TRACE rx-1 ThreadId(10) zenoh::net::routing::interceptor::access_control: "
    "ACL (ingress): caching permissions for `fab/demo/robot/R2/cmd` ...",
    f"TRACE rx-1 ThreadId(10) zenoh::net::routing::interceptor::access_control: {ZID} on "
    f"Interface(lo)+Username(robot-R1)+Transport(Tls)+{ZID} is unauthorized to Put (ingress) "
    "on fab/demo/robot/R2/cmd",
    f"TRACE rx-1 ThreadId(10) zenoh::net::routing::interceptor::access_control: {ZID} on "
    f"Interface(lo)+Username(robot-R1)+Transport(Tls)+{ZID} is unauthorized to Delete (ingress) "
    "on fab/demo/robot/R2/cmd",
]
CACHED_DENIAL = [
    f"TRACE rx-0 ThreadId(09) zenoh::net::routing::interceptor::access_control: Using cached result: {ZID} is "
    f"unauthorized to Put (ingress) on fab/demo/robot/R2/cmd",
    "TRACE rx-0 ThreadId(09) zenoh::net::routing::interceptor: Msg intercepted!",
]


def test_denials_are_the_decisions_followed_by_an_intercepted_message(caplog: pytest.LogCaptureFixture) -> None:
    passed: list[str] = []
    dl = DenialLog(RateLimitedLog(logging.getLogger("t.acl"), interval_s=60.0), passthrough=passed.append)
    with caplog.at_level(logging.WARNING, logger="t.acl"):
        for line in CACHING:  # permissions cached for every kind of message: no denial yet
            assert dl.feed(line) is None
        assert dl.denials == []
        for _ in range(3):
            for line in CACHED_DENIAL:
                dl.feed(line)
        dl.feed("some other zenoh line\n")
    assert len(dl.denials) == 3 and dl.denials[0].user == "robot-R1" and dl.denials[0].key == "fab/demo/robot/R2/cmd"
    assert [r.getMessage() for r in caplog.records] == ["ACL denied robot-R1: Put (ingress) on fab/demo/robot/R2/cmd"]
    assert passed == ["some other zenoh line\n"]
    # A zenoh id never seen with a username is named as such.
    other = DenialLog(RateLimitedLog(logging.getLogger("t.acl2")))
    other.feed(CACHED_DENIAL[0].replace(ZID, "abcdef"))
    assert other.feed(CACHED_DENIAL[1]) is not None and other.denials[0].user == "(zenoh id abcdef)"


def test_the_example_configs(tmp_path: Path) -> None:
    init_secure(load_scenario(REPO / "scenarios" / "paper.toml"), tmp_path / "sec", hosts={"localhost": []})
    sec = str(tmp_path / "sec")
    rs = settings_of("--zenoh-config", str(REPO / "deploy" / "configs" / "router-secure.json5"), "--secure", sec)
    assert check_listen(rs, zenoh_config(rs.bus)) == ["tls/0.0.0.0:7447"]
    # The plain file in secure mode: refused naming the endpoint, not opened on plain TCP.
    rs = settings_of("--zenoh-config", str(ROUTER_JSON5), "--secure", sec)
    with pytest.raises(BusError, match=r"'tcp/0\.0\.0\.0:7447' \(flags or .*router.json5\) is not TLS"):
        zenoh_config(rs.bus)
    from bus.session import BusSettings, load_secure

    agent = BusSettings(config_file=REPO / "deploy" / "configs" / "agent-client-secure.json5",
                        secure=load_secure(tmp_path / "sec", username="robot-R1"))
    assert zenoh_config(agent).get_json("connect/endpoints") == '["tls/ROUTER-HOST:7447"]'


def test_capture_reads_zenohs_stdout_in_batches_and_passes_other_lines_on(capfd: pytest.CaptureFixture[str]) -> None:
    from deploy.router import capture_zenoh_log

    dl = DenialLog(RateLimitedLog(logging.getLogger("t.cap"), interval_s=60.0))
    with capture_zenoh_log(dl, read_every_s=0.01):
        for _ in range(2000):  # more than one batch, lines split across reads
            os.write(1, (CACHED_DENIAL[0] + "\n" + CACHED_DENIAL[1] + "\n").encode())
        os.write(1, b"an ordinary line\n")
    assert len(dl.denials) == 2000 and dl.denials[-1].key == "fab/demo/robot/R2/cmd"
    assert "an ordinary line" in capfd.readouterr().out
