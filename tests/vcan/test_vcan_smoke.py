"""Smoke tests of a real SocketCAN stack (kernel vcan), run inside the VM by scripts/test.

They pin down the kernel/python-can behaviour the service relies on: in-order delivery between
sockets on one interface, kernel-side ID filters, interoperability with can-utils, and what a send
does while the interface is down. Skipped on a host without AF_CAN (see conftest.py).
"""

from __future__ import annotations

import shutil
import subprocess
import time

import can
import pytest

pytestmark = pytest.mark.vcan

SEND_ERRORS = (can.CanOperationError, OSError)


def socketcan(channel: str, **kwargs) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=channel, **kwargs)


def recv_all(bus: can.BusABC, count: int, timeout: float = 5.0) -> list[can.Message]:
    """Receive exactly ``count`` frames, failing if one does not arrive within ``timeout``."""
    got: list[can.Message] = []
    while len(got) < count:
        msg = bus.recv(timeout=timeout)
        assert msg is not None, f"only {len(got)} of {count} frames arrived"
        got.append(msg)
    return got


def drain(bus: can.BusABC, quiet: float = 0.3) -> list[can.Message]:
    """Everything still queued on ``bus`` (returns once nothing arrives for ``quiet`` seconds)."""
    extra = []
    while (msg := bus.recv(timeout=quiet)) is not None:
        extra.append(msg)
    return extra


def key(msg: can.Message) -> tuple[int, bool, bytes]:
    return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)


def ip_link(channel: str, state: str) -> None:
    ip = shutil.which("ip") or "/sbin/ip"
    subprocess.run([ip, "link", "set", channel, state], check=True, capture_output=True, timeout=30)


def test_100_frames_arrive_complete_and_in_order(vcan_channel):
    frames = []
    for i in range(100):
        extended = i % 10 == 9
        can_id = (0x1ABC0000 + i) if extended else (0x100 + i)
        dlc = i % 9  # 0..8 bytes
        data = bytes((i + j) & 0xFF for j in range(dlc))
        frames.append(can.Message(arbitration_id=can_id, is_extended_id=extended, data=data))

    with socketcan(vcan_channel) as rx, socketcan(vcan_channel) as tx:
        for msg in frames:
            tx.send(msg)
        got = recv_all(rx, len(frames))
        extra = drain(rx)

    assert [key(m) for m in got] == [key(m) for m in frames]
    assert all(m.channel == vcan_channel for m in got)
    assert all(m.dlc == len(f.data) for m, f in zip(got, frames))
    assert extra == [], f"unexpected extra frames: {extra}"
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps), "kernel receive timestamps are not monotonic"


def test_sender_does_not_receive_its_own_frames_by_default(vcan_channel):
    with socketcan(vcan_channel) as rx, socketcan(vcan_channel) as tx:
        tx.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x01"))
        assert key(recv_all(rx, 1)[0]) == (0x42, False, b"\x01")
        assert tx.recv(timeout=0.3) is None


def test_kernel_filter_passes_only_the_requested_id(vcan_channel):
    wanted = 0x123
    others = [0x122, 0x124, 0x023, 0x523, 0x7FF, 0x000]
    sequence = []
    for round_no in range(5):
        for other in others:
            sequence.append(can.Message(arbitration_id=other, is_extended_id=False, data=bytes([round_no])))
        sequence.append(can.Message(arbitration_id=wanted, is_extended_id=False, data=bytes([0xA0 + round_no])))
    # The same ID as an extended frame must not pass a standard-frame filter.
    sequence.append(can.Message(arbitration_id=wanted, is_extended_id=True, data=b"\xee"))

    filters = [{"can_id": wanted, "can_mask": 0x7FF, "extended": False}]
    with (
        socketcan(vcan_channel, can_filters=filters) as filtered,
        socketcan(vcan_channel) as control,
        socketcan(vcan_channel) as tx,
    ):
        for msg in sequence:
            tx.send(msg)
        # The unfiltered socket proves every frame really was on the bus.
        assert [key(m) for m in recv_all(control, len(sequence))] == [key(m) for m in sequence]
        # python-can installs can_filters as CAN_RAW_FILTER and does no filtering of its own
        # afterwards, so anything else reaching `filtered` would be a kernel filter failure.
        got = recv_all(filtered, 5)
        extra = drain(filtered)

    assert [key(m) for m in got] == [(wanted, False, bytes([0xA0 + r])) for r in range(5)]
    assert extra == [], f"filter let through: {[hex(m.arbitration_id) for m in extra]}"


def test_kernel_filter_with_mask_passes_an_id_range(vcan_channel):
    filters = [{"can_id": 0x120, "can_mask": 0x7F0, "extended": False}]  # 0x120..0x12F
    ids = [0x11F, 0x120, 0x125, 0x12F, 0x130, 0x220, 0x12A]
    with socketcan(vcan_channel, can_filters=filters) as filtered, socketcan(vcan_channel) as tx:
        for can_id in ids:
            tx.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=b"\x00"))
        got = recv_all(filtered, 4)
        extra = drain(filtered)
    assert [m.arbitration_id for m in got] == [0x120, 0x125, 0x12F, 0x12A]
    assert extra == []


def test_candump_sees_frames_sent_by_python_can(vcan_channel, candump):
    frames = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("DEADBEEF")),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x18DAF110, is_extended_id=True, data=bytes(range(8))),
        can.Message(arbitration_id=0x001, is_extended_id=False, data=b"\x00\xff"),
    ]
    cap = candump(vcan_channel)
    with socketcan(vcan_channel) as tx:
        for msg in frames:
            tx.send(msg)
        time.sleep(0.2)  # let candump read the last frame before it is stopped
    lines = cap.stop()

    assert [line.split(" ", 1)[1] for line in lines] == [
        f"{vcan_channel} 123#DEADBEEF",
        f"{vcan_channel} 7FF#",
        f"{vcan_channel} 18DAF110#0001020304050607",
        f"{vcan_channel} 001#00FF",
    ]
    assert all(line.startswith("(") and ")" in line for line in lines)
    assert cap.frames()[0] == (vcan_channel, 0x123, bytes.fromhex("DEADBEEF"))


def test_python_can_receives_frames_generated_by_cangen(vcan_channel):
    cangen = shutil.which("cangen")
    assert cangen, "cangen (can-utils) is not on PATH"
    with socketcan(vcan_channel) as rx:
        # 20 frames, ID 0x321, 4 bytes, incrementing payload, 1 ms gap
        subprocess.run(
            [cangen, vcan_channel, "-n", "20", "-g", "1", "-I", "321", "-L", "4", "-D", "i"],
            check=True, timeout=60,
        )
        got = recv_all(rx, 20)
        extra = drain(rx)
    assert {m.arbitration_id for m in got} == {0x321}
    assert all(len(m.data) == 4 for m in got)
    first = int.from_bytes(got[0].data, "little")
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(first, first + 20))
    assert extra == []


def test_send_fails_while_interface_is_down_and_works_after_up(vcan_channel):
    msg = can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01\x02")
    with socketcan(vcan_channel) as tx:
        tx.send(msg)
        try:
            ip_link(vcan_channel, "down")
            for _ in range(3):  # every send fails while down, not just the first
                with pytest.raises(SEND_ERRORS, match="[Nn]etwork is down"):
                    tx.send(msg)
        finally:
            ip_link(vcan_channel, "up")

        with socketcan(vcan_channel) as rx:
            tx.send(msg)
            assert key(recv_all(rx, 1)[0]) == (0x321, False, b"\x01\x02")


def test_idle_sockets_report_a_stale_enetdown_once_after_down_up(vcan_channel):
    """A socket open while the interface went down gets a latched ENETDOWN (sk_err) that its next
    send or receive reports once - even after the interface is back up. A daemon must treat a
    single CanOperationError as transient and retry instead of giving up."""
    msg = can.Message(arbitration_id=0x55, is_extended_id=False, data=b"\x55")
    with socketcan(vcan_channel) as rx, socketcan(vcan_channel) as tx:
        try:
            ip_link(vcan_channel, "down")
        finally:
            ip_link(vcan_channel, "up")

        with pytest.raises(SEND_ERRORS, match="[Nn]etwork is down"):
            tx.send(msg)  # stale error from the down event
        tx.send(msg)  # ...reported once, then the socket works again

        with pytest.raises(SEND_ERRORS, match="[Nn]etwork is down"):
            rx.recv(timeout=2.0)
        assert key(recv_all(rx, 1)[0]) == (0x55, False, b"\x55")
        assert drain(rx) == []
