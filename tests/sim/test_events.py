"""What a subscriber sees while the simulated arm is armed, moved and
disarmed: state-machine transitions and command lifecycle events, in order."""

from __future__ import annotations

from collections.abc import Callable

from bbd_simtest import SO101, SimDaemon, drive, events_until, step

from bbd.rpc.schema import Event

Sim = Callable[..., SimDaemon]

TERMINAL = {"succeeded", "failed", "cancelled"}


def _lifecycles(events: list[Event]) -> dict[str, list[tuple[int, str, str]]]:
    """execution id -> [(index in the stream, command, status)]."""
    out: dict[str, list[tuple[int, str, str]]] = {}
    for i, ev in enumerate(events):
        if ev.type == "CommandEvent":
            _, command, exec_id = ev.topic
            out.setdefault(exec_id, []).append((i, command, ev.payload["status"]))
    return out


def _transitions(events: list[Event], kind: str) -> list[tuple[str, str]]:
    return [(e.payload["from"], e.payload["to"]) for e in events
            if e.type == "Transition" and e.payload.get("kind") == kind]


def test_transitions_and_command_events_in_order(sim: Sim) -> None:
    d = sim(SO101)
    with d.client() as c:
        state_sub = c.subscribe(["state_machine"])
        command_sub = c.subscribe(["command"])

        arm = c.execute_wait("arm")
        assert arm.ok and c.state().state == "idle"  # state settled before the reply
        first = c.execute("move_to", {"positions": {"shoulder_pan": 1.0}, "velocity": 0.5})
        step(c, 20)
        second = c.execute("move_to", {"positions": {"elbow_flex": 0.4}})
        assert drive(c, second).ok
        disarm = c.execute_wait("disarm")
        assert disarm.ok and c.state().state == "disarmed"

        ids = {"arm": arm.id, "first": first, "second": second, "disarm": disarm.id}
        machine = events_until(state_sub, lambda got: len(_transitions(got, "safety")) >= 3
                               and len(_transitions(got, "operational")) >= 2)
        commands = events_until(command_sub, lambda got: all(
            any(s in TERMINAL for _, _, s in _lifecycles(got).get(i, [])) for i in ids.values()))
        # and nothing after those (a quiet moment is enough: all is done)
        machine += list(state_sub.events(timeout=0.2))
        commands += list(command_sub.events(timeout=0.05))

    assert _transitions(machine, "safety") == [
        ("disarmed", "armed"), ("armed", "disarming"), ("disarming", "disarmed")]
    assert _transitions(machine, "operational") == [("disarmed", "idle"), ("idle", "disarmed")]

    assert all(e.type == "Transition" for e in machine)
    life = _lifecycles(commands)
    statuses = {name: [s for _, _, s in life[i]] for name, i in ids.items()}
    assert statuses == {
        "arm": ["started", "succeeded"],
        "first": ["started", "cancelled"],
        "second": ["started", "succeeded"],
        "disarm": ["started", "succeeded"],
    }
    assert [life[i][0][1] for i in ids.values()] == ["arm", "move_to", "move_to", "disarm"]
    index = {(name, s): k for name, i in ids.items() for k, _, s in life[i]}
    # each command ends before the next begins; the preempted move is
    # cancelled before its successor starts (motion holds one at a time)
    assert index[("arm", "succeeded")] < index[("first", "started")]
    assert index[("first", "cancelled")] < index[("second", "started")]
    assert index[("second", "succeeded")] < index[("disarm", "started")]
