"""``microfab host SITE.toml --name HOST``: one host's share of a cell spread over several hosts.

Requires: a site plan (``SitePlan``, TOML) naming the scenario, and for every host its router's endpoint and
the processes it runs; the scenario file on every host. Provides, on the named host: its router (listening on
the host's endpoint, linked to every other host's router), then its blackboard replica (if it holds one; once
it is up, this host publishes the scenario on it — idempotently: a stored scenario equal to its own is left as
it is), the plant, machines, robots and orders the plan gives it — each a
client of this host's router with the other routers as fallback — supervised (a crashed process is restarted
with the same id, ``RESTARTS`` times; not the plant) until a signal stops them all. ``--secure DIR`` runs all of
it with TLS, per-process credentials and the ACL (``microfab secure init SCENARIO --site-plan SITE.toml``
makes DIR with a certificate per host for the addresses of its endpoint). ``--zenoh-config`` is never used
here: every endpoint comes from the plan.

Site plan::

    scenario = "../scenarios/paper.toml"     # relative to the plan file
    [[hosts]]
    name = "infra"
    router = "tls/10.0.0.1:7447"             # its router listens here; the others connect here
    blackboard = "bb-a"                      # this host holds a blackboard replica (and publishes the scenario)
    [[hosts]]
    name = "floor"
    router = "tls/10.0.0.2:7447"
    plant = true
    robots = ["R1", "R2"]                    # or "all"; likewise machines, orders
    [[hosts]]
    name = "cell"
    router = "tls/10.0.0.3:7447"
    blackboard = "bb-b"                      # a second replica (blackboard/server.py: what it guarantees)
    machines = "all"
    orders = "all"
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from blackboard.client import Blackboard
from bus.bridge import Bus
from bus.keys import Keys
from bus.messages import Id
from bus.runtime import run_process
from bus.session import BusSettings, load_secure
from deploy.launcher import Launcher, ProcSpec, python_module_argv
from deploy.router import _endpoint_host
from fabcore.errors import LaunchError, ScenarioError, StaleWrite
from fabcore.scenario import Scenario, load_scenario

log = logging.getLogger("microfab.host")

RESTARTS = 3
Ids = list[Id] | Literal["all"]


class HostPlan(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: Id
    router: str = Field(description="endpoint of this host's router (tcp/ or tls/ADDR:PORT)")
    blackboard: Id | None = None
    plant: bool = False
    robots: Ids = []
    machines: Ids = []
    orders: Ids = []


class SitePlan(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    scenario: Path
    hosts: list[HostPlan]

    @model_validator(mode="after")
    def _unique_hosts(self) -> SitePlan:
        names = [h.name for h in self.hosts]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"hosts must be named uniquely (got {names})")
        if sum(h.plant for h in self.hosts) != 1:
            raise ValueError("exactly one host runs the plant")
        bbs = [h.blackboard for h in self.hosts if h.blackboard]
        if not bbs:
            raise ValueError("some host must hold the blackboard")
        if len(set(bbs)) != len(bbs):
            raise ValueError(f"blackboard replicas must have distinct ids (got {bbs})")
        return self

    def host(self, name: str) -> HostPlan:
        for h in self.hosts:
            if h.name == name:
                return h
        raise ScenarioError(f"the site plan has no host {name!r} (hosts: {', '.join(x.name for x in self.hosts)})")

    def routers(self) -> list[str]:
        return [h.router for h in self.hosts]


def _resolve(ids: Ids, every: Sequence[str]) -> list[str]:
    return list(every) if ids == "all" else list(ids)


@dataclass(frozen=True)
class Assignment:
    """What one host runs, with the ``all`` shorthands resolved against the scenario."""

    host: HostPlan
    robots: list[str]
    machines: list[str]
    orders: list[str]


def assign(plan: SitePlan, scenario: Scenario) -> dict[str, Assignment]:
    """Every host's processes; ScenarioError unless every robot, machine and order of the scenario runs on
    exactly one host and every id the plan names is in the scenario."""
    every = {"robots": [r.id for r in scenario.robots], "machines": [m.id for m in scenario.machines],
             "orders": [o.id for o in scenario.orders]}
    out = {h.name: Assignment(h, _resolve(h.robots, every["robots"]), _resolve(h.machines, every["machines"]),
                              _resolve(h.orders, every["orders"])) for h in plan.hosts}
    for what, ids in every.items():
        placed = [i for a in out.values() for i in getattr(a, what)]
        unknown = sorted(set(placed) - set(ids))
        missing = sorted(set(ids) - set(placed))
        twice = sorted({i for i in placed if placed.count(i) > 1})
        for problem, bad in (("not in the scenario", unknown), ("on no host", missing), ("on two hosts", twice)):
            if bad:
                raise ScenarioError(f"site plan: {what} {', '.join(bad)} {problem}")
    return out


def load_plan(path: Path) -> tuple[SitePlan, Scenario]:
    """The plan (its scenario path made absolute) and the scenario; ScenarioError naming the file."""
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
        plan = SitePlan.model_validate(raw)
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ScenarioError(f"{path}: {err}") from None
    except ValidationError as err:
        first = err.errors()[0]
        raise ScenarioError(f"{path}: {'.'.join(str(p) for p in first['loc'])}: {first['msg']}") from None
    plan = plan.model_copy(update={"scenario": (path.parent / plan.scenario).resolve()})
    scenario = load_scenario(plan.scenario)
    assign(plan, scenario)
    return plan, scenario


def host_addresses(plan: SitePlan) -> dict[str, list[str]]:
    """Each host's router address, for its certificate (``microfab secure init --site-plan``)."""
    return {h.name: [_endpoint_host(h.router)] for h in plan.hosts}


@dataclass(frozen=True, kw_only=True)
class HostSettings:
    plan: SitePlan
    scenario: Scenario
    name: str
    secure: Path | None = None
    db: Path = Path("blackboard.sqlite3")
    max_rtf: float = 20.0
    log_level: str = "INFO"
    agents_wait_s: float = 600.0  # the plant waits this long for every agent: the hosts of a site start one by one


def host_specs(st: HostSettings, keys: Keys) -> list[ProcSpec]:
    """The processes of host ``st.name`` in start order, the router excluded (``router_spec``)."""
    a = assign(st.plan, st.scenario)[st.name]
    mine = a.host.router
    connect = [arg for ep in [mine, *(r for r in st.plan.routers() if r != mine)] for arg in ("--connect", ep)]
    common = [*connect, "--site", st.scenario.site, "--log-level", st.log_level]
    scen = ["--scenario", str(st.plan.scenario)]
    specs: list[ProcSpec] = []
    if a.host.blackboard:
        specs.append(ProcSpec(name="blackboard", infrastructure=True, max_restarts=RESTARTS,
                              ready_key=keys.alive("blackboard", a.host.blackboard),
                              argv=python_module_argv("blackboard", *common, "--id", a.host.blackboard,
                                                      "--db", str(st.db))))
    if a.host.plant:
        specs.append(ProcSpec(name="plant", ready_key=keys.alive("plant", "plant"),
                              argv=python_module_argv("plant", *common, *scen, "--max-rtf", str(st.max_rtf),
                                                      "--wait-for-agents", "--wait-for-agents-s",
                                                      str(st.agents_wait_s))))
    for kind, ids in (("machine", a.machines), ("robot", a.robots), ("order", a.orders)):
        for aid in ids:
            specs.append(ProcSpec(name=f"{kind}-{aid}", ready_key=keys.alive(kind, aid), essential=kind == "machine",
                                  max_restarts=RESTARTS, ready_timeout_s=120.0,
                                  argv=python_module_argv(kind, "--id", aid, *common, *scen)))
    return specs


def router_spec(st: HostSettings) -> ProcSpec:
    mine = st.plan.host(st.name).router
    others = [arg for r in st.plan.routers() if r != mine for arg in ("--connect", r)]
    extra = ["--host", st.name] if st.secure is not None else []
    return ProcSpec(name="router", infrastructure=True, max_restarts=RESTARTS,
                    argv=python_module_argv("router", "--listen", mine, *others, "--site", st.scenario.site,
                                            "--id", st.name, *extra))


async def publish_scenario(bb: Blackboard, scenario: Scenario) -> str:
    """Store ``scenario`` unless the blackboard holds it already (every host with a replica publishes it, and a
    restarted host again); a different stored scenario is replaced (logged). Returns the stored version."""
    key = bb.keys.scenario()
    try:
        version = await bb.put_acked(key, scenario, expect=None)
        log.info("published scenario %r (version %s)", scenario.name, version)
        return version
    except StaleWrite:
        stored = await bb.get(key)
    if stored is not None and stored.v == scenario:
        log.info("scenario %r already published (version %s)", scenario.name, stored.timestamp)
        return stored.timestamp or ""
    version = await bb.put_acked(key, scenario)
    log.warning("replaced the stored scenario %r with %r (version %s)", stored.v.name if stored else None,
                scenario.name, version)
    return version


async def serve_host(st: HostSettings, *, poll_s: float = 0.5) -> int:
    """Start this host's processes, publish the scenario if it holds the blackboard, supervise until
    cancelled; everything is stopped on the way out."""
    host = st.plan.host(st.name)
    launcher = Launcher(None, secure=st.secure)
    connect = (host.router, *(r for r in st.plan.routers() if r != host.router))
    secure = None if st.secure is None else load_secure(st.secure, username="launcher")
    settings = BusSettings(site=st.scenario.site, mode="client", connect=connect, secure=secure)
    try:
        await launcher.start(router_spec(st))
        async with Bus.open(settings) as bus:
            launcher.bus = bus
            await bus.wait_alive([bus.keys.alive("router", st.name)], timeout_s=60)
            for spec in host_specs(st, bus.keys):
                await launcher.start(spec)
                if spec.name == "blackboard":
                    await publish_scenario(Blackboard(bus, writer="launcher"), st.scenario)
            log.info("host %s is up: %d processes", st.name, len(launcher.running))
            while True:
                await launcher.revive()
                await asyncio.sleep(poll_s)
    except LaunchError as err:
        log.error("host %s: %s", st.name, err)
        return 1
    finally:
        await launcher.stop()


def _host(args: argparse.Namespace) -> int:
    plan, scenario = load_plan(args.site_plan)
    plan.host(args.name)
    st = HostSettings(plan=plan, scenario=scenario, name=args.name, secure=args.secure, db=args.db,
                      max_rtf=args.max_rtf, log_level=args.log_level, agents_wait_s=args.agents_wait_s)
    return run_process(lambda: serve_host(st), name=f"host {args.name}")


def build_subcommands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    if "host" in sub.choices:  # installed already (deploy/secure.py installs it too)
        return
    p = sub.add_parser("host", help="run one host's processes of a site plan (router, agents), supervised")
    p.add_argument("site_plan", type=Path, metavar="SITE.toml")
    p.add_argument("--name", required=True, help="this host's name in the plan")
    p.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="TLS + credentials + ACL from DIR (microfab secure init --site-plan SITE.toml)")
    p.add_argument("--db", type=Path, default=Path("blackboard.sqlite3"), help="the blackboard's SQLite file")
    p.add_argument("--max-rtf", type=float, default=20.0, help="the plant's cap on simulated/wall speed")
    p.add_argument("--agents-wait-s", type=float, default=600.0, metavar="S",
                   help="how long the plant waits for every agent of the site (the hosts start one by one)")
    p.add_argument("--log-level", default="INFO")
    p.set_defaults(func=_host, proc="host")
