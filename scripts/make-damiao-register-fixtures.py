#!/usr/bin/env python3
"""Writes drivers/tests/fixtures/damiao_register_frames.json: Damiao 0x7FF
management frames as the vendor's own `dmcan` SDK sends them (through a fake
serial port that keeps what is written), and register replies the SDK's
reader accepts, with the values it reads from them.

    python3 -m venv /tmp/sdk && /tmp/sdk/bin/pip install dmcan==0.1.3.5
    /tmp/sdk/bin/python scripts/make-damiao-register-fixtures.py
"""

import json
import pathlib
import struct

import dmcan

OUT = pathlib.Path(__file__).resolve().parent.parent / "drivers/tests/fixtures/damiao_register_frames.json"


class FakeSerial:
    """Keeps every USB-CAN packet written; answers reads with queued bytes."""

    def __init__(self):
        self.is_open = False
        self.written = []
        self.replies = b""

    def open(self):
        self.is_open = True

    def close(self):
        self.is_open = False

    def write(self, data):
        self.written.append(bytes(data))

    def read_all(self):
        out, self.replies = self.replies, b""
        return out


def can_frames(serial):
    """(id, data) of each packet: id in bytes 13–14, the 8 data bytes at 21–28."""
    out = [(p[13] | p[14] << 8, p[21:29].hex()) for p in serial.written]
    serial.written = []
    return out


port = FakeSerial()
mc = dmcan.MotorControl(port)
motor = dmcan.Motor(dmcan.DM_Motor_Type.DM4340, 0x01, 0x11)
mc.addMotor(motor)
frames = []


def sent(name, call, **fields):
    call()
    for can_id, data in can_frames(port):
        if can_id == 0x7FF:
            frames.append({"kind": "management", "name": name, "id": can_id, "data": data, **fields})


sent("read PMAX", lambda: mc._MotorControl__read_RID_param(motor, 21), message="read-register", slave_id=1, register=21)
sent("write TMAX 10.0", lambda: mc._MotorControl__write_motor_param(motor, 23, 10.0), message="write-register",
     slave_id=1, register=23, value=10.0)
sent("write MST_ID 0x11", lambda: mc._MotorControl__write_motor_param(motor, 7, 0x11), message="write-register",
     slave_id=1, register=7, value=0x11)
sent("store", lambda: mc.save_motor_param(motor), message="store", slave_id=1)
sent("refresh", lambda: mc.refresh_motor_status(motor), message="refresh", slave_id=1)


def usb_packet(can_id, data):
    """A received frame as the adapter wraps it: AA 11 … id (LE u32) at 3–6, data at 7–14, 55."""
    return bytes([0xAA, 0x11, 0x08]) + struct.pack("<I", can_id) + bytes(data) + bytes([0x55])


# Replies on the master id, read by the SDK's own parser.
for rid, raw, want in [(21, struct.pack("<f", 12.5), 12.5), (22, struct.pack("<f", 8.0), 8.0),
                       (23, struct.pack("<f", 28.0), 28.0), (7, struct.pack("<I", 0x11), 0x11)]:
    data = bytes([0x01, 0x00, 0x33, rid]) + raw
    port.replies = usb_packet(0x11, data)
    mc.recv_set_param_data()
    got = motor.temp_param_dict[rid]
    assert got == want, (rid, got, want)
    frames.append({"kind": "register-reply", "name": f"register {rid} reply", "id": 0x11, "data": data.hex(),
                   "slave_id": 1, "register": rid, "value": want})

OUT.parent.mkdir(parents=True, exist_ok=True)
OUT.write_text(json.dumps({"made_by": "scripts/make-damiao-register-fixtures.py", "sdk": "dmcan 0.1.3.5",
                           "dm4340_table": {"pmax": 12.5, "vmax": 8.0, "tmax": 28.0},
                           "frames": frames}, indent=1) + "\n")
print(f"{OUT}: {len(frames)} frames")
