from bus.messages import RobotCmd
from plant.node import TickGate


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def cmd(rid: str, k: int, active: bool = True) -> RobotCmd:
    return RobotCmd(robot_id=rid, k=k, v_mps=0.1, omega_radps=0.0, active=active)


def test_tick_waits_for_every_participant_and_joining_robots_do_not_block() -> None:
    g = TickGate(timeout_s=1.0, clock=FakeClock())
    assert g.ready()  # nobody participates: the clock may run
    g.offer(cmd("R1", 0), 0)
    g.offer(cmd("R2", 0), 0)
    assert g.ready()
    g.next_tick()
    assert not g.ready() and g.waiting_for() == ["R1", "R2"]
    g.offer(cmd("R1", 1), 1)
    assert g.waiting_for() == ["R2"]
    g.offer(cmd("R2", 0), 1)  # a stale command for an old tick does not count
    assert not g.ready()
    g.offer(cmd("R2", 1), 1)
    assert g.ready()


def test_inactive_robots_leave_and_silent_robots_become_overdue() -> None:
    clock = FakeClock()
    g = TickGate(timeout_s=1.0, clock=clock)
    g.offer(cmd("R1", 0), 0)
    g.offer(cmd("R2", 0), 0)
    g.next_tick()
    g.offer(cmd("R2", 1, active=False), 1)
    assert g.waiting_for() == ["R1"]
    clock.t = 0.5
    assert g.overdue(since_tick_start_s=0.0) == []
    clock.t = 1.6
    assert g.overdue(since_tick_start_s=0.0) == ["R1"]
    g.drop("R1")
    assert g.ready()


def test_first_command_of_a_tick_is_kept() -> None:
    g = TickGate(timeout_s=1.0, clock=FakeClock())
    g.offer(cmd("R1", 0), 0)
    g.next_tick()
    first = RobotCmd(robot_id="R1", k=1, v_mps=0.2, omega_radps=0.0, active=True)
    g.offer(first, 1)
    g.offer(RobotCmd(robot_id="R1", k=1, v_mps=-0.2, omega_radps=0.0, active=True), 1)
    assert g.latest["R1"] == first


def test_a_stale_command_of_a_rejoining_robot_counts_it_in_but_does_not_drive_it() -> None:
    g = TickGate(timeout_s=1.0, clock=FakeClock())
    g.offer(cmd("R1", 4), 4)
    g.drop("R1")
    g.latest.pop("R1", None)  # as PlantNode._drop does: the plant brakes it
    g.offer(cmd("R1", 2), 5)  # its answer to a posture from before the drop
    assert "R1" in g.participants and g.ready()  # counted in, not holding up this tick
    assert "R1" not in g.latest  # and not driven by an old command
    g.next_tick()
    assert not g.ready()  # from the next tick on it is waited for
    g.offer(cmd("R1", 6), 6)
    assert g.ready() and g.latest["R1"].k == 6


def test_a_late_command_of_a_participant_never_drives_it() -> None:
    g = TickGate(timeout_s=1.0, clock=FakeClock())
    g.offer(cmd("R1", 7), 7)
    g.next_tick()
    late = RobotCmd(robot_id="R1", k=6, v_mps=0.4, omega_radps=0.0, active=True)  # a burst after a pause
    g.offer(late, 8)
    assert g.latest["R1"].k == 7 and not g.ready()  # still the tick-7 command, and tick 8 still waits for R1


def test_a_robot_whose_join_comes_in_after_its_tick_is_waited_for_from_the_next() -> None:
    # A robot starting a leg joins standing still for the tick it saw (k=3); the plant stepped that tick before
    # the join came in. Standing still either way — but its first moving command (tick 4) must be applied, not
    # skipped, or where the robot is depends on how late the join came (the machine's load).
    g = TickGate(timeout_s=1.0, clock=FakeClock())
    g.offer(cmd("R1", 3), 4)
    assert "R1" in g.participants and not g.ready() and g.waiting_for() == ["R1"]
    g.offer(cmd("R1", 4), 4)
    assert g.ready() and g.latest["R1"].k == 4
