"""PubSub: subtree delivery, type filters, bounded drop-oldest queues."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bbd.messages import JointState, Text, Transition
from bbd.pubsub import PubSub
from bbd.testing import drain


def js(p: float) -> JointState:
    return JointState(names=["j"], positions=[p], velocities=[0.0], efforts=[0.0])


def test_subscribers_get_their_path_and_everything_below() -> None:
    ps = PubSub()
    root = ps.subscribe(["sensor"])
    arm = ps.subscribe(["sensor", "arm"])
    other = ps.subscribe(["sensor", "leg"])
    everything = ps.subscribe([])
    assert ps.publish(["sensor", "arm", "wrist"], js(1.0)) == 3
    ps.publish(["sensor"], js(2.0))
    assert [m.topic for m in drain(root)] == [("sensor", "arm", "wrist"), ("sensor",)]
    assert [m.payload.positions[0] for m in drain(arm)] == [1.0]
    assert drain(other) == []
    assert len(drain(everything)) == 2


def test_prefix_matches_whole_segments_only() -> None:
    ps = PubSub()
    sub = ps.subscribe(["sens"])
    ps.publish(["sensor"], js(1.0))
    assert drain(sub) == []


def test_type_filters_by_class_or_name() -> None:
    ps = PubSub()
    by_class = ps.subscribe(["x"], types=[JointState])
    by_name = ps.subscribe(["x"], types=["Text"])
    by_base = ps.subscribe(["x"], types=["Payload"])
    ps.publish(["x"], js(0.0))
    ps.publish(["x"], Text(text="hi"))
    assert [m.type for m in drain(by_class)] == ["JointState"]
    assert [m.type for m in drain(by_name)] == ["Text"]
    assert len(drain(by_base)) == 2


def test_full_queue_drops_the_oldest_and_counts() -> None:
    ps = PubSub()
    sub = ps.subscribe(["s"], maxsize=3)
    for i in range(10):
        ps.publish(["s"], js(float(i)))
    assert sub.dropped == 7
    first = sub.get_nowait()
    assert first.payload.positions == [7.0]  # the newest survive
    assert first.dropped == 7
    assert sub.dropped == 0  # reset by the read
    assert [m.payload.positions[0] for m in drain(sub)] == [8.0, 9.0]
    assert sub.dropped_total == 7 and ps.stats()["dropped"] == 7


def test_a_slow_subscriber_does_not_affect_others() -> None:
    ps = PubSub()
    slow = ps.subscribe(["s"], maxsize=1)
    fast = ps.subscribe(["s"], maxsize=100)
    for i in range(50):
        ps.publish(["s"], js(float(i)))
    assert len(drain(fast)) == 50 and fast.dropped == 0
    assert slow.dropped == 49


def test_get_waits_and_async_iteration_ends_on_close(any_loop) -> None:  # type: ignore[no-untyped-def]
    async def body() -> list[float]:
        ps = PubSub()
        sub = ps.subscribe(["t"])
        got: list[float] = []

        async def reader() -> None:
            async for m in sub:
                got.append(m.payload.positions[0])

        task = asyncio.create_task(reader())
        await asyncio.sleep(0)
        ps.publish(["t"], js(1.0))
        ps.publish(["t"], js(2.0))
        await asyncio.sleep(0)
        sub.close()
        await asyncio.wait_for(task, 5)
        return got

    assert any_loop(body) == [1.0, 2.0]


def test_closed_subscription_receives_nothing() -> None:
    ps = PubSub()
    sub = ps.subscribe(["t"])
    sub.close()
    sub.close()
    assert ps.publish(["t"], js(0.0)) == 0
    assert ps.subscriber_count() == 0


def test_callback_subscriptions_and_a_failing_callback() -> None:
    ps = PubSub()
    seen: list[str] = []

    def bad(_: object) -> None:
        raise RuntimeError("subscriber bug")

    ps.subscribe_callback(["state_machine"], bad)
    h = ps.subscribe_callback(["state_machine"], lambda m: seen.append(m.payload.to),
                              types=[Transition])
    ps.publish(["state_machine"], Transition(from_="a", to="b"))  # does not raise
    ps.publish(["state_machine"], Text(text="filtered"))
    h.close()
    ps.publish(["state_machine"], Transition(from_="b", to="c"))
    assert seen == ["b"]


def test_a_callback_may_unsubscribe_during_publish() -> None:
    ps = PubSub()
    calls: list[int] = []
    holder: list[object] = []

    def once(_: object) -> None:
        calls.append(1)
        holder[0].close()  # type: ignore[attr-defined]

    holder.append(ps.subscribe_callback(["t"], once))
    ps.publish(["t"], js(0.0))
    ps.publish(["t"], js(0.0))
    assert calls == [1]


def test_messages_carry_topic_and_a_unix_timestamp() -> None:
    ps = PubSub()
    sub = ps.subscribe("t")
    ps.publish("t", js(0.0), ts=123.5)
    m = sub.get_nowait()
    assert m.topic == ("t",) and m.ts == 123.5


@pytest.mark.parametrize("bad", [["a", ""], ["a", 3]])
def test_bad_topics_are_refused(bad: list[object]) -> None:
    with pytest.raises(ValueError):
        PubSub().publish(bad, js(0.0))  # type: ignore[arg-type]


@given(n=st.integers(0, 60), maxsize=st.integers(1, 20), reads=st.integers(0, 60))
def test_queue_keeps_the_newest_and_accounts_for_every_message(n: int, maxsize: int,
                                                               reads: int) -> None:
    ps = PubSub()
    sub = ps.subscribe(["q"], maxsize=maxsize)
    got: list[float] = []
    dropped = 0
    for i in range(n):
        ps.publish(["q"], js(float(i)))
        if i < reads:  # interleave some reads
            m = sub.get_nowait()
            got.append(m.payload.positions[0])
            dropped += m.dropped
    for m in drain(sub):
        got.append(m.payload.positions[0])
        dropped += m.dropped
    assert got == sorted(got)  # order kept
    assert len(got) + dropped == n  # nothing lost silently
    assert sub.qsize() == 0 and sub.dropped == 0
    if n:
        assert got[-1] == n - 1  # the newest always survives
