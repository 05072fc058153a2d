"""A secure router (TLS on loopback, user/password, the ACL generated from the paper scenario) and a secure
blackboard as real processes; real zenoh clients in this test process hold the credentials named in each test.

Every denial is checked twice: what the victim or a viewer sees (the forged message never arrives; a marker
put after it does, so no test waits on a sleep) and the router's log line for it.
"""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from blackboard.client import Blackboard
from bus.bridge import Bus, Handler, Request
from bus.messages import (
    BidReply,
    OrderState,
    Posture,
    RobotCmd,
    RobotState,
    TaskRecord,
    encode,
)
from bus.samples import Received
from bus.session import BusSettings, load_secure
from deploy.secure import init_secure
from fabcore.errors import BlackboardError, BusTimeout
from fabcore.scenario import load_scenario
from tests.conftest import REPO, Cell, Proc, free_port, run

pytestmark = pytest.mark.multiprocess

SITE = "demo"  # scenarios/paper.toml's site


class SecureCell(Cell):
    secure_dir: Path

    @property
    def endpoint(self) -> str:
        return f"tls/127.0.0.1:{self.port}"

    def as_(self, username: str) -> BusSettings:
        return BusSettings(site=self.site, mode="client", connect=(self.endpoint,),
                           secure=load_secure(self.secure_dir, username=username))

    def start_router(self) -> Proc:
        return self.spawn("router", "router", "--secure", str(self.secure_dir), "--listen", self.endpoint, "--site",
                   self.site)

    def start_blackboard(self, db: Path | None = None) -> Proc:
        return self.spawn("blackboard", "blackboard", "--secure", str(self.secure_dir), "--connect", self.endpoint,
                   "--site", self.site, "--db", str(self.tmp / "bb.sqlite3"))

    def router_log(self) -> str:
        return self.procs["router"].log()


@pytest.fixture(scope="module")
def secure_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureCell]:
    tmp = tmp_path_factory.mktemp("secure")
    c = SecureCell(tmp=tmp, port=free_port(), site=SITE)
    c.secure_dir = tmp / "secure"
    init_secure(load_scenario(REPO / "scenarios" / "paper.toml"), c.secure_dir, hosts={"localhost": []})
    c.start_router()
    c.start_blackboard()
    try:
        async def ready() -> None:
            async with Bus.open(c.as_("viewer")) as v:
                await c.wait_alive(v, ("router", "router"), ("blackboard", "bb"), timeout_s=30)

        run(ready(), timeout_s=40)
        yield c
    finally:
        c.stop_all()


async def wait_denied(cell: SecureCell, user: str, message: str, key: str, *, timeout_s: float = 10.0) -> None:
    """Until the router has logged the denial of ``message`` by ``user`` on ``key``."""
    want = re.compile(rf"ACL denied {re.escape(user)}: {re.escape(message)} \(ingress\) on {re.escape(key)}\b")
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not want.search(cell.router_log()):
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"router did not log the denial {want.pattern}:\n{cell.router_log()[-3000:]}")
        await asyncio.sleep(0.05)


def raw_client(cell: SecureCell, *, user: str | None, password: str | None, tls: bool = True) -> zenoh.Session:
    """A bare zenoh client that gives up after 3 s (our BusSettings retry for ever)."""
    conf = zenoh.Config()
    scheme = "tls" if tls else "tcp"
    for key, value in [("mode", '"client"'), ("connect/endpoints", json.dumps([f"{scheme}/127.0.0.1:{cell.port}"])),
                       ("connect/timeout_ms", "3000"), ("scouting/multicast/enabled", "false"),
                       ("transport/link/tls/root_ca_certificate",
                        json.dumps(str(cell.secure_dir / "ca" / "ca.pem")))]:
        conf.insert_json5(key, value)
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(conf)


def posture(robot_id: str) -> Posture:
    return Posture(robot_id=robot_id, k=0, x_m=0.0, y_m=0.0, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0, t_s=0.0)


def cmd(robot_id: str, k: int) -> RobotCmd:
    return RobotCmd(robot_id=robot_id, k=k, v_mps=0.1, omega_radps=0.0, active=True)


def test_no_credentials_wrong_password_and_plain_tcp_are_refused(secure_cell: SecureCell) -> None:
    with pytest.raises(zenoh.ZError):
        raw_client(secure_cell, user=None, password=None)
    with pytest.raises(zenoh.ZError):
        raw_client(secure_cell, user="robot-R1", password="not-the-password")
    with pytest.raises(zenoh.ZError):
        raw_client(secure_cell, user="robot-R1", password="x", tls=False)
    # The right password opens a session (the same code path: the refusals above are the credentials').
    cred = json.loads((secure_cell.secure_dir / "credentials" / "robot-R1.json").read_text())
    raw_client(secure_cell, user=cred["user"], password=cred["password"]).close()


def test_robot_puts_only_its_own_keys(secure_cell: SecureCell) -> None:
    async def main() -> None:
        async with Bus.open(secure_cell.as_("viewer")) as viewer, Bus.open(secure_cell.as_("robot-R1")) as r1:
            k = viewer.keys
            # Declared in this order on one link: once a cmd arrives, the posture subscription is in place too.
            postures = viewer.subscribe(k.all_robots("posture"), mode="fifo")
            cmds = viewer.subscribe(k.all_robots("cmd"), mode="fifo")
            for attempt in range(200):  # until the subscriptions' declarations have reached the router
                r1.put(k.cmd("R1"), cmd("R1", attempt), block=True)
                try:
                    async with asyncio.timeout(0.2):
                        await cmds.__anext__()
                        break
                except TimeoutError:
                    continue
            else:
                raise AssertionError("R1's own cmd never reached the viewer")
            # Forgeries, then a marker on R1's own key: the router keeps one client's messages in order.
            r1.put(k.cmd("R2"), cmd("R2", 1), block=True)
            r1.put(k.posture("R2"), posture("R2"), block=True)
            r1.put(k.posture("R1"), posture("R1"), block=True)
            r1.put(k.cmd("R1"), cmd("R1", 9999), block=True)
            received: list[RobotCmd] = []
            async with asyncio.timeout(10):
                while not received or received[-1].k != 9999:
                    received.append((await cmds.__anext__()).v)
            assert [c.robot_id for c in received] == ["R1"] * len(received), received
            with pytest.raises(TimeoutError):
                async with asyncio.timeout(0.5):
                    got = await postures.__anext__()
                    raise AssertionError(f"a robot's posture put went through: {got}")
            await wait_denied(secure_cell, "robot-R1", "Put", k.cmd("R2"))
            await wait_denied(secure_cell, "robot-R1", "Put", k.posture("R2"))
            await wait_denied(secure_cell, "robot-R1", "Put", k.posture("R1"))

    run(main(), timeout_s=60)


def test_no_agent_deletes_and_no_robot_writes_another_entitys_state(secure_cell: SecureCell) -> None:
    async def main() -> None:
        async with Bus.open(secure_cell.as_("viewer")) as viewer, Bus.open(secure_cell.as_("robot-R1")) as r1:
            k = viewer.keys
            states = viewer.subscribe(k.all_states("robot"), mode="fifo", include_deletes=True)
            mine = RobotState(robot_id="R1", status="idle", t_s=0.0)
            for _ in range(100):  # until the subscription is in place
                r1.put(k.state("robot", "R1"), mine, block=True)
                try:
                    async with asyncio.timeout(0.2):
                        await states.__anext__()
                        break
                except TimeoutError:
                    continue
            r1.delete(k.state("robot", "R2"))
            r1.delete(k.state("robot", "R1"))  # not even its own: nothing in the cell deletes
            r1.put(k.state("robot", "R2"), RobotState(robot_id="R2", status="idle", t_s=0.0), block=True)
            r1.put(k.state("order", "O1"), OrderState(order_id="O1", status="failed", quantity=1, budget=0.0,
                                                     t_s=0.0), block=True)
            marker = RobotState(robot_id="R1", status="idle", t_s=99.0)
            r1.put(k.state("robot", "R1"), marker, block=True)
            got: list[Received[RobotState]] = []
            async with asyncio.timeout(10):
                while not got or got[-1].v is None or got[-1].v.t_s != 99.0:
                    got.append(await states.__anext__())
            assert all(r.key == k.state("robot", "R1") and not r.deleted for r in got), got
            await wait_denied(secure_cell, "robot-R1", "Delete", k.state("robot", "R2"))
            await wait_denied(secure_cell, "robot-R1", "Delete", k.state("robot", "R1"))
            await wait_denied(secure_cell, "robot-R1", "Put", k.state("robot", "R2"))
            await wait_denied(secure_cell, "robot-R1", "Put", k.state("order", "O1"))

    run(main(), timeout_s=60)


def test_robot_cannot_serve_another_robots_bid_or_hold_its_token(secure_cell: SecureCell) -> None:
    async def main() -> None:
        async with Bus.open(secure_cell.as_("robot-R1")) as r1, Bus.open(secure_cell.as_("order-O1")) as o1, \
                Bus.open(secure_cell.as_("viewer")) as viewer:
            k = r1.keys
            served: list[str] = []

            def bidder(robot_id: str) -> Handler:
                async def handler(req: Request) -> None:
                    served.append(robot_id)
                    req.reply(k.bid("robot", robot_id), BidReply(auction_id="a1", bidder=robot_id, cost=0.0))
                return handler

            r1.serve(k.bid("robot", "R1"), bidder("R1"))
            r1.serve(k.bid("robot", "R2"), bidder("R2"))
            r1.declare_token(k.alive("robot", "R1"))
            r1.declare_token(k.alive("robot", "R2"))
            await viewer.wait_alive([k.alive("robot", "R1")], timeout_s=10)
            assert k.alive("robot", "R2") not in await viewer.alive(k.all_alive("robot"), timeout_s=2.0)
            replies: list[str] = []
            for _ in range(50):  # until R1's queryable declaration has reached the router
                got = await o1.query_raw(k.all_bids("robot"), payload=b"{}", timeout_s=2.0)
                replies = [r.key for r in got if not isinstance(r, str)]
                if replies:
                    break
            # The order hears R1 only. (The call for bids reaches R1's session through its own queryable, and
            # zenoh hands it to every matching queryable of that session, the forged one too: its reply on
            # R2's key is what the router drops.)
            assert replies == [k.bid("robot", "R1")], replies
            assert "R1" in served
            await wait_denied(secure_cell, "robot-R1", "Declare Queryable", k.bid("robot", "R2"))
            await wait_denied(secure_cell, "robot-R1", "Reply", k.bid("robot", "R2"))
            await wait_denied(secure_cell, "robot-R1", "Liveliness Token", k.alive("robot", "R2"))

    run(main(), timeout_s=60)


def test_machine_cannot_award_and_viewer_cannot_put(secure_cell: SecureCell) -> None:
    async def main() -> None:
        async with Bus.open(secure_cell.as_("robot-R2")) as r2, Bus.open(secure_cell.as_("machine-M1")) as m1, \
                Bus.open(secure_cell.as_("order-O1")) as o1, Bus.open(secure_cell.as_("viewer")) as viewer:
            k = r2.keys
            awards: list[bytes | None] = []

            async def on_award(req: Request) -> None:
                awards.append(req.payload)
                req.reply(k.award("robot", "R2"), b'{"auction_id": "a", "bidder": "R2", "accepted": false}')

            r2.serve(k.award("robot", "R2"), on_award)
            for _ in range(50):
                if await o1.query_raw(k.award("robot", "R2"), payload=b"order", timeout_s=2.0):
                    break
            assert awards and awards[-1] == b"order"
            got = await m1.query_raw(k.award("robot", "R2"), payload=b"machine", timeout_s=2.0)
            assert got == [] and b"machine" not in awards
            await wait_denied(secure_cell, "machine-M1", "Query", k.award("robot", "R2"))

            states = o1.subscribe(k.all_states("order"), mode="fifo")
            for _ in range(100):
                viewer.put(k.state("order", "O1"), OrderState(order_id="O1", status="running", quantity=1,
                                                              budget=1.0, t_s=0.0), block=True)
                o1_own = OrderState(order_id="O1", status="running", quantity=1, budget=2.0, t_s=0.0)
                o1.put(k.state("order", "O1"), o1_own, block=True)
                try:
                    async with asyncio.timeout(0.2):
                        first = await states.__anext__()
                        break
                except TimeoutError:
                    continue
            else:
                raise AssertionError("the order's own state never arrived")
            assert first.v.budget == 2.0  # not the viewer's
            await wait_denied(secure_cell, "viewer", "Put", k.state("order", "O1"))

    run(main(), timeout_s=60)


def test_acknowledged_puts_are_the_writers_own(secure_cell: SecureCell) -> None:
    """R1 may query only its own ``@blackboard/put/robot-R1``: through another writer's key (R2's, or the bare
    one) the router denies the query and nothing is written; through its own, the blackboard checks the write
    against R1's rights and refuses another order's task record and an order's state, naming why."""
    async def main() -> None:
        async with Bus.open(secure_cell.as_("robot-R1")) as r1:
            k = r1.keys
            forged = TaskRecord(task_id="T9", kind="transport", order_id="O1", part=0, status="failed",
                                assignee="R1")
            for writer in ("robot-R2", None):  # denied by the router: no answer, a timeout
                with pytest.raises(BusTimeout):
                    await Blackboard(r1, writer=writer).put_acked(k.task("T9"), forged, deadline_s=2.0)
            own = Blackboard(r1, writer="robot-R1")
            with pytest.raises(BlackboardError, match="awards to it"):  # no stored award of T9 to R1
                await own.put_acked(k.task("T9"), forged, deadline_s=20.0)
            with pytest.raises(BlackboardError, match="may not write"):
                await own.put_acked(k.state("order", "O1"), OrderState(
                    order_id="O1", status="failed", quantity=1, budget=0.0, t_s=0.0), deadline_s=20.0)
            assert await own.get(k.task("T9")) is None
            await wait_denied(secure_cell, "robot-R1", "Query", k.blackboard_put("robot-R2"))
            await wait_denied(secure_cell, "robot-R1", "Query", k.blackboard_put())

    run(main(), timeout_s=90)


def test_allowed_operations_work_through_the_blackboard(secure_cell: SecureCell) -> None:
    scenario = load_scenario(REPO / "scenarios" / "paper.toml")

    async def main() -> None:
        async with Bus.open(secure_cell.as_("launcher")) as launcher, \
                Bus.open(secure_cell.as_("robot-R1")) as r1, Bus.open(secure_cell.as_("viewer")) as viewer:
            k = launcher.keys
            version = await Blackboard(launcher, writer="launcher").put_acked(k.scenario(), scenario, deadline_s=20)
            assert version
            got = await Blackboard(viewer).get(k.scenario())
            assert got is not None and got.v.name == scenario.name
            state = RobotState(robot_id="R1", status="idle", t_s=1.0)
            bb = Blackboard(viewer)
            for _ in range(100):  # (an earlier test of this module stored another state of R1: wait for ours)
                r1.put(k.state("robot", "R1"), state, block=True)
                stored = await bb.get(k.state("robot", "R1"))
                if stored is not None and stored.v == state:
                    break
                await asyncio.sleep(0.05)
            assert stored is not None and stored.v == state
            assert encode(stored.v) == encode(state)
        # Processes doing their job are never denied anything (the denials above are the attacks').
        for who in ("blackboard-bb", "launcher", "viewer: Declare", "viewer: Query", "robot-R1: Put (ingress) on "
                    "fab/demo/robot/R1/state"):
            assert f"ACL denied {who}" not in secure_cell.router_log(), secure_cell.router_log()[-3000:]

    run(main(), timeout_s=60)
