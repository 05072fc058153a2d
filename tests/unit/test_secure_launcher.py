"""deploy.launcher: a secure launch adds ``--secure DIR`` to every child that takes the bus flags."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

from deploy.launcher import Launcher, ProcSpec


def test_secure_launch_passes_secure_to_every_bus_child(tmp_path: Path) -> None:
    lines: list[str] = []
    echo = [sys.executable, "-c", "import sys; print(' '.join(sys.argv[1:]))"]

    async def main() -> None:
        launcher = Launcher(None, sink=lines.append, secure=tmp_path / "sec")
        try:
            await launcher.start(ProcSpec(name="robot", argv=[*echo, "robot", "--id", "R1"]))
            await launcher.start(ProcSpec(name="tool", argv=[*echo, "tool"], bus_flags=False))
            await launcher.start(ProcSpec(name="given", argv=[*echo, "x", "--secure", "other"]))
            for name in ("robot", "tool", "given"):
                assert await launcher.wait_for(name) == 0
        finally:
            await launcher.stop()

    asyncio.run(asyncio.wait_for(main(), 30))
    assert f"[robot] robot --id R1 --secure {tmp_path / 'sec'}" in lines
    assert "[tool] tool" in lines
    assert "[given] x --secure other" in lines
    plain = Launcher(None)
    assert plain.argv_of(ProcSpec(name="r", argv=["a"])) == ["a"]
