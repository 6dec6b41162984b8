"""The python-can side of Foresight's CAN handle (loaded by drivers/src/can/bus.rs).

Rust calls these with the GIL held; python-can's blocking waits release it.
Frames cross as plain tuples: (id, extended, error, remote, data, timestamp).
"""

import sys

import can

# Several threads (readers, simulated motors) share the GIL; switch often so
# none waits long for another's bytecode.
sys.setswitchinterval(0.0005)


def open_bus(interface, channel, bitrate):
    kwargs = {"interface": interface, "channel": channel}
    if bitrate:
        kwargs["bitrate"] = bitrate
    if interface == "virtual":
        # The virtual bus has no bitrate and drops nothing: keep it that way.
        kwargs.pop("bitrate", None)
    return can.Bus(**kwargs)


def _tuple(msg):
    return (
        msg.arbitration_id,
        msg.is_extended_id,
        msg.is_error_frame,
        msg.is_remote_frame,
        bytes(msg.data),
        msg.timestamp,
    )


def recv_many(bus, timeout, limit):
    """Waits up to `timeout` s for one frame, then takes what else is queued."""
    msg = bus.recv(timeout)
    if msg is None:
        return []
    out = [_tuple(msg)]
    while len(out) < limit:
        msg = bus.recv(0.0)
        if msg is None:
            break
        out.append(_tuple(msg))
    return out


def send_many(bus, frames):
    """Sends (id, extended, data) tuples in order; returns how many went out."""
    sent = 0
    for arbitration_id, extended, data in frames:
        bus.send(can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data))
        sent += 1
    return sent


def send_error_frame(bus):
    bus.send(can.Message(is_error_frame=True))


def shutdown(bus):
    bus.shutdown()
