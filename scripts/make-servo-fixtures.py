#!/usr/bin/env python3
"""Writes drivers/tests/fixtures/servo_packets.json: packets as the vendors'
own SDKs build them (ROBOTIS `dynamixel-sdk` for Protocol 2.0, Feetech
`feetech-servo-sdk` for SCS/STS), which the serial drivers' tests compare
with byte for byte.

The SDKs are not project dependencies; run this in a scratch environment:

    python3 -m venv /tmp/sdk && /tmp/sdk/bin/pip install dynamixel-sdk==4.1.0 feetech-servo-sdk==1.0.0
    /tmp/sdk/bin/python scripts/make-servo-fixtures.py

Instruction packets are what the SDK writes to its port. Status packets
(the motors' replies) are framed with the SDK's own CRC and byte stuffing,
and each is checked by handing it to the SDK's reader, which must accept
it and read back the same values.
"""

import json
import pathlib

import dynamixel_sdk as dxl
import scservo_sdk as scs

OUT = pathlib.Path(__file__).resolve().parent.parent / "drivers/tests/fixtures/servo_packets.json"


class FakePort:
    """A port that keeps what is written and answers with queued bytes."""

    def __init__(self):
        self.written = []
        self.replies = bytearray()
        self.is_using = False
        self.baudrate = 1_000_000
        self.tx_time_per_byte = 0.01

    def clearPort(self):
        pass

    def writePort(self, packet):
        self.written.append(bytes(packet))
        return len(packet)

    def readPort(self, length):
        out, self.replies = self.replies[:length], self.replies[length:]
        return list(out)

    def getBytesAvailable(self):
        return len(self.replies)

    def setPacketTimeout(self, packet_length):
        pass

    def setPacketTimeoutMillis(self, msec):
        pass

    def isPacketTimeout(self):
        return not self.replies

    def take(self):
        (packet,) = self.written
        self.written = []
        self.is_using = False  # left set by a read that timed out
        return packet


def le(value, n):
    return list(int(value).to_bytes(n, "little", signed=value < 0))


fixtures = []


def add(protocol, name, kind, packet, **fields):
    fixtures.append({"protocol": protocol, "name": name, "kind": kind, "hex": bytes(packet).hex(), **fields})


# --- Dynamixel Protocol 2.0 -------------------------------------------------
ph2 = dxl.PacketHandler(2.0)
port = FakePort()


def dxl_frame(id_, instruction, params):
    """Header, length, stuffing and CRC as the SDK's addStuffing/updateCRC make them."""
    body = [0xFF, 0xFF, 0xFD, 0x00, id_, 0, 0, instruction] + list(params) + [0, 0]
    n = len(body) - 7
    body[5], body[6] = n & 0xFF, n >> 8
    body = ph2.addStuffing(body)
    crc = ph2.updateCRC(0, body, len(body) - 2)
    body[-2], body[-1] = crc & 0xFF, crc >> 8
    return bytes(body)


def dxl_instruction(name, call, id_, instruction, params):
    call()
    add("dynamixel2", name, "instruction", port.take(), id=id_, instruction=instruction, params=bytes(params).hex())


dxl_instruction("ping", lambda: ph2.ping(port, 1), 1, 0x01, [])
dxl_instruction("read present position", lambda: ph2.read4ByteTx(port, 3, 132), 3, 0x02, le(132, 2) + le(4, 2))
dxl_instruction("write torque enable", lambda: ph2.write1ByteTxOnly(port, 7, 64, 1), 7, 0x03, le(64, 2) + [1])
dxl_instruction(
    "write goal position", lambda: ph2.write4ByteTxOnly(port, 1, 116, 2048), 1, 0x03, le(116, 2) + le(2048, 4)
)
dxl_instruction("reboot", lambda: ph2.reboot(port, 4), 4, 0x08, [])
# A goal whose bytes contain FF FF FD must go out as FF FF FD FD. The SDK's
# txPacket loses that (its addStuffing returns the stuffed packet as a new
# list, which txPacket drops) and sends it unstuffed; so this packet is
# framed with the SDK's addStuffing and updateCRC directly, as its replies are.
stuffed = [0xFF, 0xFF, 0xFD, 0x00]
ph2.writeTxOnly(port, 2, 116, 4, stuffed)
assert port.take().hex().count("fffffd") == 2, "the SDK began stuffing: take its txPacket again"
params = le(116, 2) + stuffed
add("dynamixel2", "write with byte stuffing", "instruction", dxl_frame(2, 0x03, params), id=2, instruction=0x03,
    params=bytes(params).hex())

goals = {1: 2048, 2: 1024, 3: 3072, 4: 2000, 5: 2100, 6: 1500, 7: 4095}
sw = dxl.GroupSyncWrite(port, ph2, 116, 4)
for i, g in goals.items():
    sw.addParam(i, le(g, 4))
sw.txPacket()
params = le(116, 2) + le(4, 2) + sum(([i] + le(g, 4) for i, g in goals.items()), [])
add("dynamixel2", "sync write goal position, 7 motors", "instruction", port.take(), id=0xFE, instruction=0x83,
    params=bytes(params).hex())

sr = dxl.GroupSyncRead(port, ph2, 132, 4)
for i in goals:
    sr.addParam(i)
sr.txPacket()
params = le(132, 2) + le(4, 2) + list(goals)
add("dynamixel2", "sync read present position, 7 motors", "instruction", port.take(), id=0xFE, instruction=0x82,
    params=bytes(params).hex())

br = dxl.GroupBulkRead(port, ph2)
br.addParam(1, 132, 4)
br.addParam(2, 126, 2)
br.txPacket()
params = [1] + le(132, 2) + le(4, 2) + [2] + le(126, 2) + le(2, 2)
add("dynamixel2", "bulk read", "instruction", port.take(), id=0xFE, instruction=0x92, params=bytes(params).hex())


def dxl_status(id_, error, params):
    """A status packet framed with the SDK's own stuffing and CRC."""
    return dxl_frame(id_, 0x55, [error] + list(params))


# Replies the SDK's reader accepts, with the values it reads from them.
packet = dxl_status(1, 0, le(1020, 2) + [52])
port.replies += packet
model, result, error = ph2.ping(port, 1)
port.take()
assert (model, result, error) == (1020, dxl.COMM_SUCCESS, 0), (model, result, error)
add("dynamixel2", "ping reply (XM430-W350, firmware 52)", "status", packet, id=1, error=0,
    params=bytes(le(1020, 2) + [52]).hex())

position = -123456
packet = dxl_status(3, 0, le(position, 4))
port.replies += packet
value, result, error = ph2.read4ByteTxRx(port, 3, 132)
port.take()
assert (value, result) == (position & 0xFFFFFFFF, dxl.COMM_SUCCESS), (value, result)
add("dynamixel2", "present position reply (multi-turn, negative)", "status", packet, id=3, error=0,
    params=bytes(le(position, 4)).hex())

# The alert bit (0x80): a hardware error status is set on the motor.
packet = dxl_status(5, 0x80, le(2048, 4))
port.replies += packet
value, result, error = ph2.read4ByteTxRx(port, 5, 132)
port.take()
assert (value, error) == (2048, 0x80), (value, error)
add("dynamixel2", "reply with the alert bit", "status", packet, id=5, error=0x80, params=bytes(le(2048, 4)).hex())

packet = dxl_status(2, 0, stuffed)
port.replies += packet
value, result, error = ph2.read4ByteTxRx(port, 2, 116)
port.take()
assert (value, result) == (0x00FDFFFF, dxl.COMM_SUCCESS), (hex(value), result)
add("dynamixel2", "reply with byte stuffing", "status", packet, id=2, error=0, params=bytes(stuffed).hex())

# --- Feetech SCS/STS (STS3215: little-endian words) -------------------------
scs.SCS_SETEND(0)
ph0 = scs.PacketHandler(0)
port = FakePort()


def scs_instruction(name, call, id_, instruction, params):
    call()
    add("feetech", name, "instruction", port.take(), id=id_, instruction=instruction, params=bytes(params).hex())


scs_instruction("ping", lambda: ph0.ping(port, 1), 1, 0x01, [])
scs_instruction("read present position", lambda: ph0.readTx(port, 3, 56, 2), 3, 0x02, [56, 2])
scs_instruction("write torque enable", lambda: ph0.write1ByteTxOnly(port, 6, 40, 1), 6, 0x03, [40, 1])
scs_instruction("write goal position", lambda: ph0.write2ByteTxOnly(port, 1, 42, 2048), 1, 0x03, [42] + le(2048, 2))

goals = {1: 2048, 2: 1000, 3: 3000, 4: 2047, 5: 1024, 6: 3500}
sw = scs.GroupSyncWrite(port, ph0, 42, 2)
for i, g in goals.items():
    sw.addParam(i, le(g, 2))
sw.txPacket()
params = [42, 2] + sum(([i] + le(g, 2) for i, g in goals.items()), [])
add("feetech", "sync write goal position, 6 motors", "instruction", port.take(), id=0xFE, instruction=0x83,
    params=bytes(params).hex())

sr = scs.GroupSyncRead(port, ph0, 56, 2)
for i in goals:
    sr.addParam(i)
sr.txPacket()
params = [56, 2] + list(goals)
add("feetech", "sync read present position, 6 motors", "instruction", port.take(), id=0xFE, instruction=0x82,
    params=bytes(params).hex())


def scs_status(id_, error, params):
    body = [0xFF, 0xFF, id_, len(params) + 2, error] + list(params)
    return bytes(body + [(~sum(body[2:])) & 0xFF])


packet = scs_status(1, 0, le(2570, 2))
port.replies += packet
value, result, error = ph0.read2ByteTxRx(port, 1, 56)
port.take()
assert (value, result, error) == (2570, scs.COMM_SUCCESS, 0), (value, result, error)
add("feetech", "present position reply", "status", packet, id=1, error=0, params=bytes(le(2570, 2)).hex())

# Sign-magnitude: bit 15 is the sign of a speed (here −100 steps/s).
speed = 0x8000 | 100
packet = scs_status(4, 0, le(speed, 2))
port.replies += packet
value, result, error = ph0.read2ByteTxRx(port, 4, 58)
port.take()
assert value == speed and scs.SCS_TOHOST(value, 15) == -100 and scs.SCS_TOSCS(-100, 15) == speed, value
add("feetech", "present speed reply, negative (sign-magnitude)", "status", packet, id=4, error=0,
    params=bytes(le(speed, 2)).hex(), signed_value=-100, sign_bit=15)

# Error byte 0x20: overload.
packet = scs_status(2, 0x20, le(1000, 2))
port.replies += packet
value, result, error = ph0.read2ByteTxRx(port, 2, 56)
port.take()
assert error == 0x20, error
add("feetech", "reply with the overload error", "status", packet, id=2, error=0x20, params=bytes(le(1000, 2)).hex())

OUT.parent.mkdir(parents=True, exist_ok=True)
header = {
    "made_by": "scripts/make-servo-fixtures.py",
    "sdks": {"dynamixel-sdk": "4.1.0", "feetech-servo-sdk": "1.0.0"},
    "packets": fixtures,
}
OUT.write_text(json.dumps(header, indent=1) + "\n")
print(f"{OUT}: {len(fixtures)} packets")
