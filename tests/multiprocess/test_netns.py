"""A secure cell across four network namespaces joined by veth links, each started by ``microfab host``.

Hosts (the issue's layout, two blackboard replicas): infra (router + replica bb-a), plant (router + plant), robots
(router + robots), orders (router + machines + orders + replica bb-b). Mid-run every process of the infra host (its
supervisor, router and bb-a) is killed with SIGKILL and the host started again, then the robots' link goes down for
3 s (if the run is still going): the run completes, bb-a comes back (it aligned from bb-b before its token), and
nothing acknowledged is lost (every task record seen on the bus during the run is an ancestor of the final record).
The namespaces hang off a bridge in a fifth ("switch") namespace, so the test changes nothing in the root
namespace; they and every process in them are removed at the end whatever happens. Needs root and ``ip netns``:
without them the test fails loudly, unless ``MICROFAB_ALLOW_NO_NETNS=1`` lets it skip (CI must not set it).

The probe runs inside the orders namespace (``python -m tests.multiprocess.test_netns probe ...``): it is a viewer
client of that host's router, so everything it sees crossed the routers' links.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]

HOSTS = ("infra", "plant", "robots", "orders")
SUBNET = "10.77.0"
PORT = 7447
RUN_BOUND_S = 420.0  # the paper scenario on 2 loaded cores, through four routers


def _ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess[str]:
    argv = ["ip", *(["netns", "exec", ns, "ip"] if ns else []), *args]
    return subprocess.run(argv, capture_output=True, text=True, timeout=30, check=check)


def netns_available() -> str | None:
    """None if this process can create network namespaces, else why not."""
    if shutil.which("ip") is None:
        return "no `ip` command"
    if os.geteuid() != 0:
        return "not root"
    probe = f"mfprobe{os.getpid()}"
    res = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=30)
    if res.returncode != 0:
        return f"`ip netns add` failed: {res.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=30)
    return None


@dataclass
class Netns:
    """The switch namespace with a bridge, and one namespace per host with a veth into the bridge."""

    tag: str
    hosts: tuple[str, ...]
    made: list[str] = field(default_factory=list)

    def ns(self, host: str) -> str:
        return f"mf{self.tag}{host}"

    @property
    def switch(self) -> str:
        return f"mf{self.tag}sw"

    def address(self, host: str) -> str:
        return f"{SUBNET}.{self.hosts.index(host) + 1}"

    def create(self) -> None:
        subprocess.run(["ip", "netns", "add", self.switch], check=True, timeout=30)
        self.made.append(self.switch)
        _ip("link", "add", "br0", "type", "bridge", ns=self.switch)
        _ip("link", "set", "br0", "up", ns=self.switch)
        for i, host in enumerate(self.hosts):
            ns = self.ns(host)
            subprocess.run(["ip", "netns", "add", ns], check=True, timeout=30)
            self.made.append(ns)
            a, b = f"mf{self.tag}a{i}", f"mf{self.tag}b{i}"
            _ip("link", "add", a, "type", "veth", "peer", "name", b, ns=self.switch)
            _ip("link", "set", a, "master", "br0", ns=self.switch)
            _ip("link", "set", a, "up", ns=self.switch)
            _ip("link", "set", b, "netns", ns, ns=self.switch)
            _ip("link", "set", b, "name", "eth0", ns=ns)
            _ip("addr", "add", f"{self.address(host)}/24", "dev", "eth0", ns=ns)
            _ip("link", "set", "eth0", "up", ns=ns)
            _ip("link", "set", "lo", "up", ns=ns)

    def link(self, host: str, up: bool) -> None:
        _ip("link", "set", "eth0", "up" if up else "down", ns=self.ns(host))

    def kill_all(self, host: str) -> list[int]:
        """SIGKILL every process of ``host``'s namespace (its host's crash); the pids killed."""
        pids = subprocess.run(["ip", "netns", "pids", self.ns(host)], capture_output=True, text=True, timeout=30)
        killed = []
        for pid in pids.stdout.split():
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)
                killed.append(int(pid))
        return killed

    def destroy(self) -> None:
        for ns in reversed(self.made):
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=30)
            for pid in pids.stdout.split():
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
        self.made.clear()


@contextlib.contextmanager
def namespaces(hosts: tuple[str, ...]) -> Iterator[Netns]:
    net = Netns(tag=str(os.getpid() % 100000), hosts=hosts)
    try:
        net.create()
        yield net
    finally:
        net.destroy()


def write_site_plan(path: Path, net: Netns, scenario: Path) -> None:
    roles = {"infra": 'blackboard = "bb-a"', "plant": "plant = true", "robots": 'robots = "all"',
             "orders": 'blackboard = "bb-b"\nmachines = "all"\norders = "all"'}
    text = f'scenario = "{scenario}"\n'
    for host in net.hosts:
        text += f'\n[[hosts]]\nname = "{host}"\nrouter = "tls/{net.address(host)}:{PORT}"\n{roles[host]}\n'
    path.write_text(text, encoding="utf-8")


@dataclass
class HostProc:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    def stop(self) -> None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGTERM)
            try:
                self.popen.wait(30)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(10)


def wait_up(p: HostProc, *, timeout_s: float, since: int = 0) -> None:
    """Until the host's supervisor logged that all its processes are up (bounded; fails if it exited); only the
    log from character ``since`` on counts (a restarted host appends to its log)."""
    deadline = time.monotonic() + timeout_s
    while f"host {p.name} is up" not in p.log.read_text(errors="replace")[since:]:
        if p.popen.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"host {p.name} did not come up:\n{p.log.read_text(errors='replace')[-4000:]}")
        time.sleep(0.2)


def in_ns(net: Netns, host: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", net.ns(host), *argv]


def start_host(net: Netns, host: str, plan: Path, secure: Path, tmp: Path) -> HostProc:
    log = tmp / f"host-{host}.log"
    with log.open("ab") as f:
        p = subprocess.Popen(in_ns(net, host, sys.executable, "-m", "deploy.cli", "host", str(plan), "--name", host,
                                   "--secure", str(secure), "--db", str(tmp / f"bb-{host}.sqlite3")),
                             cwd=REPO, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    return HostProc(host, p, log)


def probe(net: Netns, host: str, plan: Path, secure: Path, *args: str, timeout_s: float) -> dict[str, object]:
    res = subprocess.run(in_ns(net, host, sys.executable, "-m", "tests.multiprocess.test_netns", "probe", str(plan),
                               "--host", host, "--secure", str(secure), *args),
                         cwd=REPO, capture_output=True, text=True, timeout=timeout_s + 30)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    if res.returncode != 0 or not lines:
        raise AssertionError(f"probe {args} failed ({res.returncode}):\n{res.stdout[-2000:]}\n{res.stderr[-4000:]}")
    out: dict[str, object] = json.loads(lines[-1])
    return out


def probe_start(net: Netns, host: str, plan: Path, secure: Path, *args: str, log: Path) -> tuple[
        subprocess.Popen[str], Path]:
    """``probe`` in the background (its output in ``log``), once it watches; ``probe_finish`` waits for it."""
    with log.open("w") as f:
        p = subprocess.Popen(in_ns(net, host, sys.executable, "-m", "tests.multiprocess.test_netns", "probe", str(plan),
                                   "--host", host, "--secure", str(secure), *args),
                             cwd=REPO, stdout=f, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while "watching" not in log.read_text(errors="replace"):
        if p.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"probe {args} did not start:\n{log.read_text(errors='replace')[-3000:]}")
        time.sleep(0.2)
    return p, log


def probe_finish(started: tuple[subprocess.Popen[str], Path], *, timeout_s: float) -> dict[str, object]:
    p, log = started
    try:
        p.wait(timeout_s + 30)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(10)
    text = log.read_text(errors="replace")
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        raise AssertionError(f"probe failed ({p.returncode}):\n{text[-4000:]}")
    out: dict[str, object] = json.loads(lines[-1])
    return out


SCENARIOS = [
    pytest.param("paper.toml", RUN_BOUND_S, id="paper"),
    # 6 robots, 6 machines, 8 orders: many minutes on 2 loaded cores, a soak test.
    pytest.param("cell.toml", 1500.0, id="cell", marks=pytest.mark.skipif(
        os.environ.get("MICROFAB_NETNS_CELL") != "1", reason="soak test: set MICROFAB_NETNS_CELL=1")),
]


@pytest.mark.timeout(int(1500.0 + 300))  # the largest run bound below, the start-up and the probes
@pytest.mark.parametrize(("scenario_file", "run_bound_s"), SCENARIOS)
def test_secure_cell_across_four_namespaces(tmp_path: Path, scenario_file: str, run_bound_s: float) -> None:
    why = netns_available()
    if why is not None:
        if os.environ.get("MICROFAB_ALLOW_NO_NETNS") == "1":
            pytest.skip(f"NETWORK NAMESPACES UNAVAILABLE ({why}): skipped because MICROFAB_ALLOW_NO_NETNS=1")
        pytest.fail(f"network namespaces unavailable ({why}): run as root with iproute2, or set "
                    f"MICROFAB_ALLOW_NO_NETNS=1 to skip")
    from deploy.secure import init_secure
    from deploy.site import host_addresses, load_plan

    with namespaces(HOSTS) as net:
        plan_path = tmp_path / "site.toml"
        write_site_plan(plan_path, net, REPO / "scenarios" / scenario_file)
        plan, scenario = load_plan(plan_path)
        secure = tmp_path / "secure"
        init_secure(scenario, secure, hosts=host_addresses(plan), blackboards=("bb-a", "bb-b"))
        procs: list[HostProc] = []
        try:
            for host in HOSTS:  # in order: a host's router links to the routers already up
                procs.append(start_host(net, host, plan_path, secure, tmp_path))
                wait_up(procs[-1], timeout_s=150)
            # The probe that watches the run from the orders' host (every task record on the bus, then the final
            # ones), started before the faults.
            watcher = probe_start(net, "orders", plan_path, secure, "done", "--timeout-s", str(run_bound_s),
                                  log=tmp_path / "probe-done.log")
            # Every agent alive as seen from the orders' host: tokens crossed the router links.
            alive = probe(net, "orders", plan_path, secure, "alive", "--timeout-s", "180", timeout_s=180)
            assert alive["missing"] == [], alive
            # The probe's liveliness view is the proof the routers are linked; the scenario the infra host
            # published is readable from the orders' host.
            assert alive["scenario"] == scenario.name, alive
            # Every process of the infra host (supervisor, router, replica bb-a) killed mid-run, the host started
            # again.
            orders_log = next(p.log for p in procs if p.name == "orders")
            assert " done at t=" not in orders_log.read_text(errors="replace"), "the run ended before the faults"
            killed = net.kill_all("infra")
            assert killed, "no process in the infra namespace"
            procs[0].popen.wait(30)  # the killed supervisor, reaped
            since = len(procs[0].log.read_text(errors="replace"))
            procs[0] = start_host(net, "infra", plan_path, secure, tmp_path)
            wait_up(procs[0], timeout_s=150, since=since)
            # bb-a pulled bb-b's entries before it served (its log line names the source).
            restarted = procs[0].log.read_text(errors="replace")[since:]
            assert "from bb-b" in restarted, restarted[-3000:]
            # An attack from the robots' namespace with R1's credentials: refused and logged by that host's
            # router (the supervisor forwards its children's lines, prefixed).
            attack = probe(net, "robots", plan_path, secure, "attack", "--timeout-s", "5", timeout_s=30)
            assert attack["forged_seen"] is False, attack
            deadline = time.monotonic() + 30
            robots_log = next(p.log for p in procs if p.name == "robots")
            denial = f"ACL denied robot-R1: Put (ingress) on fab/{scenario.site}/robot/R2/cmd"
            while denial not in robots_log.read_text():
                assert time.monotonic() < deadline, robots_log.read_text()[-3000:]
                time.sleep(0.2)
            # The robots' link down for 3 s.
            net.link("robots", up=False)
            time.sleep(3.0)
            net.link("robots", up=True)
            done = probe_finish(watcher, timeout_s=run_bound_s)
            assert done["not_done"] == [], done
            assert done["lost"] == [], done  # nothing acknowledged lost
            assert done["seen_records"] > 0, done
            for p in procs:
                assert p.popen.poll() is None, f"host {p.name} exited:\n{p.log.read_text()[-3000:]}"
        finally:
            for p in reversed(procs):
                p.stop()


# --- the probe, run inside a namespace ----------------------------------------------------------------
async def _probe(args: argparse.Namespace) -> dict[str, object]:
    from blackboard.client import Blackboard
    from bus.bridge import Bus
    from bus.messages import OrderState, RobotCmd, TaskRecord
    from bus.session import BusSettings, load_secure
    from deploy.site import assign, load_plan
    from fabcore.errors import BusError

    plan, scenario = load_plan(args.site_plan)
    mine = plan.host(args.host).router
    connect = (mine, *(r for r in plan.routers() if r != mine))
    user = "robot-R1" if args.what == "attack" else "viewer"
    settings = BusSettings(site=scenario.site, mode="client", connect=connect,
                           secure=load_secure(args.secure, username=user))
    deadline = time.monotonic() + args.timeout_s
    async with Bus.open(settings) as bus:
        k = bus.keys
        if args.what == "alive":
            want = {k.alive("router", h.name) for h in plan.hosts} | {k.alive("plant", "plant")}
            want |= {k.alive(kind, i) for a in assign(plan, scenario).values()
                     for kind, ids in (("robot", a.robots), ("machine", a.machines), ("order", a.orders)) for i in ids}
            want |= {k.alive("blackboard", h.blackboard) for h in plan.hosts if h.blackboard}
            seen: set[str] = set()
            while time.monotonic() < deadline and not want <= seen:
                seen = await bus.alive(k.all_alive(), timeout_s=2.0)
                await asyncio.sleep(0.5)
            stored = await Blackboard(bus).get(k.scenario())
            return {"missing": sorted(want - seen), "scenario": stored.v.name if stored else None}
        if args.what == "attack":
            # R1's session forges a marked cmd under R2's key while a viewer's session listens there (a put
            # reaches its own session's subscribers without the router: hence two sessions). The real R2's own
            # cmds do not carry the mark; a marked one at the viewer went through the router.
            viewer = BusSettings(site=scenario.site, mode="client", connect=connect,
                                 secure=load_secure(args.secure, username="viewer"))
            async with Bus.open(viewer) as watcher:
                sub = watcher.subscribe(k.cmd("R2"), mode="fifo")
                forged = RobotCmd(robot_id="R2", k=0, v_mps=1.2345, omega_radps=0.0, active=True)
                while time.monotonic() < deadline:
                    bus.put(k.cmd("R2"), forged, block=True)
                    try:
                        async with asyncio.timeout(0.5):
                            while True:
                                if (await sub.__anext__()).v.v_mps == forged.v_mps:
                                    return {"forged_seen": True}
                    except TimeoutError:
                        pass
            return {"forged_seen": False}
        bb = Blackboard(bus, get_timeout_s=5.0)
        # Every task record the bus carries (a replica re-publishes an acknowledged write once it is committed):
        # each must be an ancestor of the final record at the end — nothing acknowledged lost.
        records = bus.subscribe(k.all_tasks(), mode="fifo")
        print("watching", flush=True)  # probe_start waits for this line
        seen: dict[str, list[list[object]]] = {}

        async def drain() -> None:
            while records.pending():
                r = await records.next(timeout_s=1.0)
                hist = [list(h) for h in json.loads(r.v.model_dump_json())["history"]]
                if hist not in seen.setdefault(r.v.task_id, []):
                    seen[r.v.task_id].append(hist)

        states: dict[str, str] = {}
        while time.monotonic() < deadline:
            await drain()
            try:
                got = await bb.get_many(k.all_states("order"), OrderState)
            except BusError:
                got = {}  # a replica's host is down: the next round
            states = {r.v.order_id: r.v.status for r in got.values()}
            if states and len(states) == len(scenario.orders) and all(s == "done" for s in states.values()):
                break
            await asyncio.sleep(2.0)
        await drain()
        final = {r.v.task_id: [list(h) for h in json.loads(r.v.model_dump_json())["history"]]
                 for r in (await bb.get_many(k.all_tasks(), TaskRecord)).values()}
        lost = [f"{tid}: {h} not a prefix of {final.get(tid)}" for tid, hs in sorted(seen.items()) for h in hs
                if final.get(tid, [])[:len(h)] != h]
        return {"not_done": sorted(o.id for o in scenario.orders if states.get(o.id) != "done"), "states": states,
                "lost": lost, "seen_records": sum(len(h) for h in seen.values())}


def _main() -> int:
    ap = argparse.ArgumentParser(description="probe a namespaced cell (used by the test)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("probe")
    p.add_argument("site_plan", type=Path)
    p.add_argument("what", choices=("alive", "attack", "done"))
    p.add_argument("--host", required=True)
    p.add_argument("--secure", type=Path, required=True)
    p.add_argument("--timeout-s", type=float, default=60.0)
    args = ap.parse_args()
    print(json.dumps(asyncio.run(_probe(args))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
