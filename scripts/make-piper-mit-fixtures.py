#!/usr/bin/env python3
"""Writes drivers/tests/fixtures/piper_mit_frames.json: Piper MIT joint
commands (0x15A-0x15F) as AgileX's own `piper_sdk` packs them: its
FloatToUint over the ranges its JointMitCtrl uses, then its parser's
EncodeMessage. The Rust protocol module's tests compare byte for byte.

    python3 -m venv /tmp/sdk && /tmp/sdk/bin/pip install piper_sdk==0.6.2
    /tmp/sdk/bin/python scripts/make-piper-mit-fixtures.py
"""

import json
import pathlib

from can.message import Message
from piper_sdk.piper_msgs.msg_v2 import ArmMsgJointMitCtrl, ArmMsgType, PiperMessage
from piper_sdk.protocol.protocol_v2 import C_PiperParserV2

OUT = pathlib.Path(__file__).resolve().parent.parent / "drivers/tests/fixtures/piper_mit_frames.json"
# The ranges C_PiperInterface_V2.__JointMitCtrl encodes with.
RANGES = {"pos": (-12.5, 12.5, 16), "vel": (-45.0, 45.0, 12), "kp": (0.0, 500.0, 12), "kd": (-5.0, 5.0, 12),
          "t": (-8.0, 8.0, 8)}

parser = C_PiperParserV2()
types = [getattr(ArmMsgType, f"PiperMsgJointMitCtrl_{j}") for j in range(1, 7)]
cases = [
    (1, 0.0, 0.0, 10.0, 0.8, 0.0),
    (2, 1.2345, -3.5, 25.0, 1.5, 2.0),
    (3, -2.9, 12.0, 0.0, -0.5, -7.5),
    (4, 12.5, 45.0, 500.0, 5.0, 8.0),
    (5, -12.5, -45.0, 0.0, -5.0, -8.0),
    (6, 0.5, 0.25, 100.0, 0.0, 0.1),
]
frames = []
for joint, pos, vel, kp, kd, t in cases:
    ints = {k: parser.FloatToUint(v, *RANGES[k]) for k, v in zip(RANGES, (pos, vel, kp, kd, t))}
    msg = PiperMessage()
    msg.type_ = types[joint - 1]
    msg.arm_joint_mit_ctrl = ArmMsgJointMitCtrl(pos_ref=ints["pos"], vel_ref=ints["vel"], kp=ints["kp"],
                                                kd=ints["kd"], t_ref=ints["t"])
    tx = Message()
    parser.EncodeMessage(msg, tx)
    frames.append({"joint": joint, "position_rad": pos, "velocity_rad_s": vel, "kp": kp, "kd": kd, "torque_nm": t,
                   "id": tx.arbitration_id, "data": bytes(tx.data).hex()})

OUT.parent.mkdir(parents=True, exist_ok=True)
OUT.write_text(json.dumps({"made_by": "scripts/make-piper-mit-fixtures.py", "sdk": "piper_sdk 0.6.2",
                           "frames": frames}, indent=1) + "\n")
print(f"{OUT}: {len(frames)} frames")
