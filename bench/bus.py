"""Bus benchmark: raw zenoh against our bus layer, same topology, same run.

Starts a router and a blackboard as real processes on loopback TCP, then measures with two
client sessions in this process (one writer, one reader, both through the router):

- put -> subscriber latency (one sample in flight at a time), raw zenoh (bytes; the clock
  stops in zenoh's callback, or when the default FIFO handler's ``recv()`` returns) vs our
  layer (pydantic model -> JSON -> put -> asyncio bridge -> validated model), measured in
  alternating blocks of ``--block`` samples on one event loop (uvloop, as microfab's
  processes run; then again on the standard asyncio loop) so that load from other processes
  hits every variant alike. The blackboard sees every sample (it subscribes to fab/bench/**)
  as it does in a cell; for comparison also through a second router no blackboard listens on;
- get latency of one stored key, raw ``session.get`` vs ``Blackboard.get``;
- acknowledged put latency (reply only after the SQLite commit);
- a get of 1,000 stored keys through ``Blackboard.get_many``;
- secure against plain (issue 13): a second router + blackboard pair with TLS, user/password and the
  ACL generated from the scenario (``microfab secure init``), and our layer's put -> subscriber and
  acknowledged put through each pair, interleaved in blocks in the same run (the plant's credential
  puts a posture, the viewer's subscribes; on the plain pair the same keys without credentials).

Prints p50 / p99 and the ratio ours / raw (secure / plain for the last). Targets (issue 2): put->sub p50
within 1.5x raw, acknowledged put p99 <= 10 ms, get of 1,000 keys <= 50 ms; (issue 13) TLS + ACL put->sub
p50 <= 1.3x plain.

    python bench/bus.py [--samples 2000] [--block 20] [--json] [--only secure]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from blackboard.client import Blackboard  # noqa: E402
from bus.bridge import Bus, Subscription  # noqa: E402
from bus.keys import Keys  # noqa: E402
from bus.messages import OrderState, Posture, encode  # noqa: E402
from bus.runtime import run_loop  # noqa: E402
from bus.session import BusSettings, load_secure, zenoh_config  # noqa: E402
from deploy.run import free_port  # noqa: E402
from deploy.secure import init_secure  # noqa: E402
from fabcore.errors import BusTimeout  # noqa: E402
from fabcore.scenario import load_scenario  # noqa: E402


def pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "n": len(xs)}


def posture(k: int) -> Posture:
    return Posture(robot_id="R1", k=k, t_s=k * 0.1, x_m=1.0 + k * 1e-3, y_m=2.0, yaw_rad=0.3, v_mps=0.4,
                   omega_radps=0.1)


class RawPutSub:
    """Raw zenoh: bytes in, bytes out, on two client sessions. ``handler``: "callback" (zenoh's
    network thread hands the sample to the waiting thread: the clock stops in the callback) or
    "recv" (zenoh's default FIFO handler; the clock stops when ``recv()`` returns)."""

    def __init__(self, settings: BusSettings, key: str, *, handler: str) -> None:
        self.pub = zenoh.open(zenoh_config(settings))
        self.sub_s = zenoh.open(zenoh_config(settings))
        self.handler = handler
        self.got = threading.Event()
        self.t_recv = 0.0
        if handler == "callback":
            self.sub = self.sub_s.declare_subscriber(key, zenoh.handlers.Callback(self._cb, indirect=False))
        else:
            self.sub = self.sub_s.declare_subscriber(key)
        self.publisher = self.pub.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _cb(self, sample: zenoh.Sample) -> None:
        sample.payload.to_bytes()
        self.t_recv = time.perf_counter()
        self.got.set()

    def once(self, k: int) -> float | None:
        payload = encode(posture(k))
        self.got.clear()
        t0 = time.perf_counter()
        self.publisher.put(payload, timestamp=self.pub.new_timestamp())
        if self.handler == "callback":
            if not self.got.wait(2.0):
                return None
        else:
            self.sub.handler.recv().payload.to_bytes()
            self.t_recv = time.perf_counter()
        return self.t_recv - t0

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.close()
        self.sub_s.close()


async def ours_once(pub: Bus, key: str, sub: Subscription[Posture], k: int) -> float:
    msg = posture(k)  # built before the clock starts, as the raw variant's payload is
    t0 = time.perf_counter()
    pub.put(key, msg)  # encode + timestamp + put
    r = await anext(sub)  # the `async for` path of the subscription
    t1 = time.perf_counter()
    assert r.v.k == k
    return t1 - t0


async def put_sub_interleaved(settings: BusSettings, n: int, *, block: int) -> dict[str, list[float]]:
    """Raw (callback), raw (recv) and ours, all open at once, measured in alternating blocks of
    ``block`` samples (the first variant rotates), so that load from other processes hits every
    variant alike. The first block of each is warm-up."""
    # Keys of the same kind for every variant: the blackboard (subscribed to fab/bench/**) sees
    # each sample, parses its key and drops it as not stored, alike for raw and ours.
    keys = Keys(settings.site)
    raw_cb = RawPutSub(settings, keys.robot("R2", "cmd"), handler="callback")
    raw_recv = RawPutSub(settings, keys.robot("R3", "cmd"), handler="recv")
    out: dict[str, list[float]] = {"raw": [], "raw_recv": [], "ours": []}
    try:
        async with Bus.open(settings) as pub, Bus.open(settings) as subbus:
            key = pub.keys.robot("R1", "cmd")
            sub = subbus.subscribe(key, Posture, mode="fifo")
            await asyncio.sleep(0.5)
            k = 0
            names = list(out)
            for b in range(n // block + 1):
                for j in range(len(names)):
                    name = names[(b + j) % len(names)]
                    for _ in range(block):
                        k += 1
                        if name == "ours":
                            lat: float | None = await ours_once(pub, key, sub, k)
                        else:
                            lat = (raw_cb if name == "raw" else raw_recv).once(k)
                        if b > 0 and lat is not None:
                            out[name].append(lat)
    finally:
        raw_cb.close()
        raw_recv.close()
    return out


def raw_get(settings: BusSettings, key: str, n: int) -> list[float]:
    s = zenoh.open(zenoh_config(settings))
    lat: list[float] = []
    for i in range(n + 20):
        t0 = time.perf_counter()
        replies = [r.ok.payload.to_bytes() for r in s.get(key, timeout=2.0) if r.ok is not None]
        t1 = time.perf_counter()
        assert len(replies) == 1
        if i >= 20:
            lat.append(t1 - t0)
    s.close()
    return lat


async def ours_bb(settings: BusSettings, n: int) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"get": [], "acked": [], "get1000": []}
    async with Bus.open(settings) as bus:
        bb = Blackboard(bus)
        key = bus.keys.state("order", "bench")
        for i in range(n + 20):
            t0 = time.perf_counter()
            await bb.put_acked(key, OrderState(order_id="bench", status="running", quantity=1, budget=1.0,
                                               t_s=float(i)))
            if i >= 20:
                out["acked"].append(time.perf_counter() - t0)
        for i in range(n + 20):
            t0 = time.perf_counter()
            r = await bb.get(key, OrderState)
            t1 = time.perf_counter()
            assert r is not None
            if i >= 20:
                out["get"].append(t1 - t0)
        for i in range(1000):
            bb.put(bus.keys.state("order", f"k{i}"), OrderState(order_id=f"k{i}", status="waiting",
                                                                 quantity=1, budget=1.0, t_s=0.0))
        for _ in range(100):
            if len(await bb.get_many(bus.keys.all_states("order"), OrderState)) >= 1001:
                break
            await asyncio.sleep(0.05)
        for _ in range(30):
            t0 = time.perf_counter()
            got = await bb.get_many(bus.keys.all_states("order"), OrderState)
            out["get1000"].append(time.perf_counter() - t0)
            assert len(got) >= 1000
    return out


ROLES = ("plant", "viewer", "launcher")  # who puts postures, who subscribes, who commits the scenario


async def secure_variants(variants: dict[str, dict[str, BusSettings]], n: int, *,
                          block: int) -> dict[str, list[float]]:
    """Our layer's put -> subscriber latency through each variant's router (all open at once, measured in
    alternating blocks of ``block`` samples; the first block of each is warm-up), then the acknowledged put
    through each variant's blackboard, alternating likewise. A variant gives the settings of each of
    ``ROLES`` (the plain one: the same settings, no credentials). Keys: ``<name>`` and ``<name>_acked``."""
    out: dict[str, list[float]] = {}
    async with contextlib.AsyncExitStack() as stack:
        buses = {name: {role: await stack.enter_async_context(Bus.open(st[role])) for role in ROLES}
                 for name, st in variants.items()}
        key = Keys("bench").posture("R1")
        subs = {name: b["viewer"].subscribe(key, Posture, mode="fifo") for name, b in buses.items()}
        for name, b in buses.items():  # until each subscription is in place
            for k in range(1, 1000):
                b["plant"].put(key, posture(k))
                try:
                    async with asyncio.timeout(0.1):
                        await anext(subs[name])
                        break
                except TimeoutError:
                    continue
            else:
                raise RuntimeError(f"no sample through the {name} router")
        names = list(buses)
        k = 10_000
        for b_i in range(n // block + 1):
            for j in range(len(names)):
                name = names[(b_i + j) % len(names)]
                for _ in range(block):
                    k += 1
                    lat = await ours_once(buses[name]["plant"], key, subs[name], k)
                    if b_i > 0:
                        out.setdefault(name, []).append(lat)
        scen = load_scenario(REPO / "scenarios" / "paper.toml").model_copy(update={"site": "bench"})
        bbs = {name: Blackboard(b["launcher"], writer="launcher") for name, b in buses.items()}
        for b_i in range(max(n // 10, 2 * block) // block + 1):
            for j in range(len(names)):
                name = names[(b_i + j) % len(names)]
                for _ in range(block):
                    t0 = time.perf_counter()
                    try:
                        await bbs[name].put_acked(buses[name]["launcher"].keys.scenario(), scen)
                    except BusTimeout as err:
                        raise RuntimeError(f"{name}: {err}") from None
                    if b_i > 0:
                        out.setdefault(f"{name}_acked", []).append(time.perf_counter() - t0)
    return out


def start_secure_pair(tmp: Path, sec: Path, cli: list[str], procs: list[subprocess.Popen[bytes]], *,
                      acl_log: str) -> dict[str, BusSettings]:
    """A secure router (``--acl-log``) and blackboard of the secure directory ``sec`` (site bench); the
    settings of each of ``ROLES``."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    procs.append(subprocess.Popen([*cli, "router", "--secure", str(sec), "--listen", endpoint, "--site", "bench",
                                   "--acl-log", acl_log], cwd=REPO, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, start_new_session=True))
    procs.append(subprocess.Popen([*cli, "blackboard", "--secure", str(sec), "--connect", endpoint, "--site", "bench",
                                   "--db", str(tmp / f"bb-secure-{acl_log}.sqlite3")], cwd=REPO,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
    return {user: BusSettings(site="bench", mode="client", connect=(endpoint,), secure=load_secure(sec, username=user))
            for user in ROLES}


SECURE_ROWS = (("TLS + ACL, denials logged", "secure"), ("TLS + ACL, --acl-log off", "secure_nolog"))


def secure_result(sec: dict[str, list[float]]) -> dict[str, object]:
    out: dict[str, object] = {name: pct(xs) for name, xs in sec.items()}
    base, base_acked = pct(sec["plain"])["p50_ms"], pct(sec["plain_acked"])["p50_ms"]
    for _, name in SECURE_ROWS:
        out[f"{name}_ratio_p50"] = pct(sec[name])["p50_ms"] / base
        out[f"{name}_acked_ratio_p50"] = pct(sec[f"{name}_acked"])["p50_ms"] / base_acked
    return out


def secure_lines(res: dict[str, object], n: int) -> str:
    rows = [f"secure against plain TCP, our layer, {n} samples each, interleaved blocks (ratio: to plain)",
            f"{'put -> subscriber [ms]':<34}{'p50':>9}{'p99':>9}{'ratio p50':>11}"]
    for acked in (False, True):
        if acked:
            rows.append(f"{'acknowledged put [ms]':<34}{'p50':>9}{'p99':>9}{'ratio p50':>11}")
        sfx = "_acked" if acked else ""
        for label, name in (("plain TCP", "plain"), *SECURE_ROWS):
            r = res[name + sfx]
            assert isinstance(r, dict)
            ratio = f"{res[f'{name}{sfx}_ratio_p50']:>10.2f}x" if name != "plain" else ""
            rows.append(f"  {label:<32}{r['p50_ms']:>9.3f}{r['p99_ms']:>9.3f}{ratio}")
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--block", type=int, default=20, help="samples per variant before switching")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", choices=("all", "secure"), default="all",
                    help="secure: only the secure-against-plain measurement")
    args = ap.parse_args()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    tmp = tempfile.mkdtemp(prefix="microfab-bench-")
    cli = [sys.executable, "-m", "deploy.cli"]
    procs = [subprocess.Popen([*cli, "router", "--listen", endpoint, "--site", "bench"], cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)]
    settings = BusSettings(site="bench", mode="client", connect=(endpoint,))
    try:
        procs.append(subprocess.Popen([*cli, "blackboard", "--connect", endpoint, "--site", "bench",
                                       "--db", os.path.join(tmp, "bb.sqlite3")], cwd=REPO,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      start_new_session=True))

        async def ready() -> None:
            async with Bus.open(settings) as bus:
                await bus.wait_alive([bus.keys.alive("blackboard", "bb")], timeout_s=60)

        asyncio.run(ready())
        n = args.samples
        scenario = load_scenario(REPO / "scenarios" / "paper.toml").model_copy(update={"site": "bench"})
        sec_dir = Path(tmp) / "secure"
        init_secure(scenario, sec_dir, hosts={"localhost": []})
        variants = {"plain": dict.fromkeys(ROLES, settings),
                    "secure": start_secure_pair(Path(tmp), sec_dir, cli, procs, acl_log="denials"),
                    "secure_nolog": start_secure_pair(Path(tmp), sec_dir, cli, procs, acl_log="off")}

        async def secure_ready() -> None:
            for name in ("secure", "secure_nolog"):
                async with Bus.open(variants[name]["viewer"]) as bus:
                    await bus.wait_alive([bus.keys.alive("blackboard", "bb")], timeout_s=60)

        asyncio.run(secure_ready())
        sec = run_loop(secure_variants(variants, n, block=args.block))
        secure_res = secure_result(sec)
        if args.only == "secure":
            print(json.dumps(secure_res, indent=2) if args.json else secure_lines(secure_res, n))
            return 0
        # On the loop microfab processes run (uvloop): raw and ours interleaved in small blocks.
        pooled = run_loop(put_sub_interleaved(settings, n, block=args.block))
        raw_ps, raw_recv, ours_ps = pct(pooled["raw"]), pct(pooled["raw_recv"]), pct(pooled["ours"])
        # For comparison, the same interleaved measurement on the standard asyncio loop.
        pooled_std = asyncio.run(put_sub_interleaved(settings, n, block=args.block))
        raw_std, ours_std = pct(pooled_std["raw"]), pct(pooled_std["ours"])
        # And in a bare topology: a second router that no blackboard listens on. Raw zenoh is faster
        # there, so our fixed cost per sample weighs more in the ratio.
        bare_endpoint = f"tcp/127.0.0.1:{free_port()}"
        procs.append(subprocess.Popen([*cli, "router", "--listen", bare_endpoint, "--site", "bench"], cwd=REPO,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
        bare = BusSettings(site="bench", mode="client", connect=(bare_endpoint,))
        pooled_bare = run_loop(put_sub_interleaved(bare, n, block=args.block))
        raw_bare, ours_bare = pct(pooled_bare["raw"]), pct(pooled_bare["ours"])
        bb = run_loop(ours_bb(settings, n))
        raw_g = pct(raw_get(settings, "fab/bench/order/bench/state", n))
        ours_g = pct(bb["get"])
        acked = pct(bb["acked"])
        g1000 = pct(bb["get1000"])
    finally:
        for p in reversed(procs):
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(10)
    result = {
        "put_sub": {"raw": raw_ps, "ours": ours_ps, "ratio_p50": ours_ps["p50_ms"] / raw_ps["p50_ms"]},
        "get": {"raw": raw_g, "ours": ours_g, "ratio_p50": ours_g["p50_ms"] / raw_g["p50_ms"]},
        "put_sub_raw_recv": raw_recv,
        "put_sub_std_asyncio": {"raw": raw_std, "ours": ours_std,
                                "ratio_p50": ours_std["p50_ms"] / raw_std["p50_ms"]},
        "put_sub_router_only": {"raw": raw_bare, "ours": ours_bare,
                                "ratio_p50": ours_bare["p50_ms"] / raw_bare["p50_ms"]},
        "acked_put": acked,
        "get_1000_keys": g1000,
        "secure_vs_plain": secure_res,
        "targets": {"put_sub_ratio_p50<=1.5": ours_ps["p50_ms"] / raw_ps["p50_ms"] <= 1.5,
                    "acked_put_p99<=10ms": acked["p99_ms"] <= 10.0,
                    "get_1000_p50<=50ms": g1000["p50_ms"] <= 50.0,
                    "secure_put_sub_ratio_p50<=1.3": secure_res["secure_ratio_p50"] <= 1.3},  # type: ignore[operator]
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"bus benchmark, loopback TCP through the router, {n} samples each")
    print(f"{'measure':<28}{'raw p50':>10}{'raw p99':>10}{'ours p50':>10}{'ours p99':>10}{'ratio p50':>11}")
    for name, key in (("put -> subscriber [ms]", "put_sub"), ("get one key [ms]", "get")):
        r, o = result[key]["raw"], result[key]["ours"]  # type: ignore[index]
        print(f"{name:<28}{r['p50_ms']:>10.3f}{r['p99_ms']:>10.3f}{o['p50_ms']:>10.3f}{o['p99_ms']:>10.3f}"
              f"{result[key]['ratio_p50']:>10.2f}x")  # type: ignore[index]
    print(f"{'  raw with recv() handler':<28}{raw_recv['p50_ms']:>10.3f}{raw_recv['p99_ms']:>10.3f}"
          f"{ours_ps['p50_ms']:>10.3f}{ours_ps['p99_ms']:>10.3f}{ours_ps['p50_ms'] / raw_recv['p50_ms']:>10.2f}x")
    print(f"{'  both on std asyncio loop':<28}{raw_std['p50_ms']:>10.3f}{raw_std['p99_ms']:>10.3f}"
          f"{ours_std['p50_ms']:>10.3f}{ours_std['p99_ms']:>10.3f}{ours_std['p50_ms'] / raw_std['p50_ms']:>10.2f}x")
    print(f"{'  router only, no blackboard':<28}{raw_bare['p50_ms']:>10.3f}{raw_bare['p99_ms']:>10.3f}"
          f"{ours_bare['p50_ms']:>10.3f}{ours_bare['p99_ms']:>10.3f}{ours_bare['p50_ms'] / raw_bare['p50_ms']:>10.2f}x")
    print(f"{'acknowledged put [ms]':<28}{'':>20}{acked['p50_ms']:>10.3f}{acked['p99_ms']:>10.3f}")
    print(f"{'get of 1,000 keys [ms]':<28}{'':>20}{g1000['p50_ms']:>10.3f}{g1000['p99_ms']:>10.3f}")
    print(secure_lines(secure_res, n))
    for t, ok in result["targets"].items():  # type: ignore[union-attr]
        print(f"target {t}: {'met' if ok else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
