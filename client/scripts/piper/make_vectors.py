#!/usr/bin/env python3
"""Regenerate client/piper/src/testdata/sdk_vectors.json from piper_sdk itself.

The Rust codec tests load that JSON, so every expectation in them comes from the
vendor SDK, not from our own encoder. This script installs nothing; run it with a
virtual environment that has the pinned SDK (see requirements.txt next to it):

    python3 -m venv .venv-piper
    .venv-piper/bin/pip install -r client/scripts/piper/requirements.txt
    .venv-piper/bin/python client/scripts/piper/make_vectors.py

How:
  * TX: C_PiperInterface_V2 is attached to python-can's in-process `virtual` bus;
    a second `virtual` bus on the same channel captures what each public API call
    puts on the wire. Calls the SDK refuses (ValueError / struct.error) are
    recorded as `error` vectors: our encoder must refuse them too.
  * RX: frames are injected on the capture bus; the SDK's own reader thread
    decodes them; we read the values back through the public getters.
  * FK: C_PiperForwardKinematics (the SDK's default DH table, dh_is_offset=1),
    used by our simulator for its end-pose feedback.
"""

import argparse
import importlib.metadata
import struct
import json
import pathlib
import sys
import time

import can
from piper_sdk import C_PiperForwardKinematics, C_PiperInterface_V2

CHANNEL = "fibvla-piper-vectors"
HERE = pathlib.Path(__file__).resolve().parent
DEFAULT_OUT = HERE.parent.parent / "src" / "piper" / "testdata" / "sdk_vectors.json"

# (SDK method, positional args). Integer args are SDK integer units, MIT args floats.
TX_CASES = [
    ("EnableArm", [7]),
    ("EnableArm", [3]),
    ("EnableArm", []),
    ("EnableArm", [0xFF]),
    ("DisableArm", [7]),
    ("DisableArm", [1]),
    ("MotionCtrl_2", [0x01, 0x01, 100, 0x00]),
    ("MotionCtrl_2", [0x01, 0x00, 50, 0x00]),
    ("MotionCtrl_2", [0x01, 0x01, 30, 0xAD]),
    ("MotionCtrl_2", [0x07, 0x05, 0, 0xFF, 200, 3]),
    ("MotionCtrl_2", [0x00, 0x04, 1, 0x00, 0, 1]),
    ("ModeCtrl", [0x01, 0x02, 20]),
    ("ModeCtrl", [0x00, 0x03, 77, 0xAD]),
    ("MotionCtrl_1", [0x01, 0, 0]),
    ("MotionCtrl_1", [0x00, 0x08, 0x07]),
    ("MotionCtrl_1", [0x00, 0x03, 0x01]),
    ("EmergencyStop", [0x01]),
    ("EmergencyStop", [0x02]),
    ("ResetPiper", []),
    ("JointCtrl", [0, 0, 0, 0, 0, 0]),
    ("JointCtrl", [11459, 11459, -11459, 17189, -11459, 28648]),
    ("JointCtrl", [1, -1, 90000, -90000, 2147483647, -2147483648]),
    ("JointCtrl", [-150000, 180000, -170000, 100000, 70000, -120000]),
    ("GripperCtrl", [0, 1000, 0x01, 0]),
    ("GripperCtrl", [80000, 1000, 0x01, 0]),
    ("GripperCtrl", [50000, 2500, 0x03, 0]),
    ("GripperCtrl", [0, 0, 0x00, 0xAE]),
    ("GripperCtrl", [-1, 5000, 0x02, 0]),
    ("GripperCtrl", [70000, 0, 0x00, 0]),
    ("EndPoseCtrl", [57000, 0, 215000, 0, 85000, 0]),
    ("EndPoseCtrl", [-1000, 250500, 300000, -179999, 1, -90000]),
    ("MoveCAxisUpdateCtrl", [0x01]),
    ("MoveCAxisUpdateCtrl", [0x03]),
    ("JointMitCtrl", [1, 0.5, 0.0, 10.0, 0.8, 0.0]),
    ("JointMitCtrl", [6, -1.0, 2.0, 50.0, 1.0, 3.0]),
    ("JointMitCtrl", [2, 12.5, 45.0, 500.0, 5.0, 8.0]),
    ("JointMitCtrl", [3, -12.5, -45.0, 0.0, -5.0, -8.0]),
    ("JointMitCtrl", [4, 0.0, 0.0, 0.0, 0.0, 0.0]),
    ("JointMitCtrl", [5, 3.14159, -7.25, 123.4, -0.33, -2.5]),
    ("MasterSlaveConfig", [0xFC, 0, 0, 0]),
    ("MasterSlaveConfig", [0xFA, 0x10, 0x20, 0x10]),
    ("SearchMotorMaxAngleSpdAccLimit", [3, 0x01]),
    ("SearchMotorMaxAngleSpdAccLimit", [6, 0x02]),
    ("SearchAllMotorMaxAngleSpd", []),
    ("SearchAllMotorMaxAccLimit", []),
    ("SearchPiperFirmwareVersion", []),
    ("PiperInit", []),
    # Refused by the SDK: our encoder must refuse them as well.
    ("EnableArm", [8]),
    ("EnableArm", [7, 0x03]),
    ("DisableArm", [0]),
    ("MotionCtrl_2", [0x02, 0x01, 50, 0x00]),
    ("MotionCtrl_2", [0x01, 0x06, 50, 0x00]),
    ("MotionCtrl_2", [0x01, 0x01, 101, 0x00]),
    ("MotionCtrl_2", [0x01, 0x01, 50, 0x01]),
    ("MotionCtrl_1", [0x03, 0, 0]),
    ("MotionCtrl_1", [0x00, 0x09, 0]),
    ("MotionCtrl_1", [0x00, 0x00, 0x08]),
    ("EmergencyStop", [0x03]),
    ("GripperCtrl", [0, 5001, 0x01, 0]),
    ("GripperCtrl", [0, 1000, 0x04, 0]),
    ("GripperCtrl", [0, 1000, 0x01, 0x01]),
    ("JointCtrl", [2147483648, 0, 0, 0, 0, 0]),
    ("MoveCAxisUpdateCtrl", [0x04]),
    ("MasterSlaveConfig", [0xFB, 0, 0, 0]),
    ("MasterSlaveConfig", [0xFC, 0x30, 0, 0]),
    ("SearchMotorMaxAngleSpdAccLimit", [7, 0x01]),
    ("SearchMotorMaxAngleSpdAccLimit", [1, 0x03]),
    ("JointMitCtrl", [1, 12.6, 0.0, 10.0, 0.8, 0.0]),
    ("JointMitCtrl", [1, -13.0, 0.0, 10.0, 0.8, 0.0]),
]


def hexs(data):
    return bytes(data).hex().upper()


def drain(bus, settle=0.05):
    """All frames that arrive until the bus has been quiet for `settle` seconds."""
    frames = []
    while True:
        msg = bus.recv(timeout=settle)
        if msg is None:
            return frames
        frames.append(msg)


def tx_vectors(piper, cap):
    out = []
    for call, args in TX_CASES:
        drain(cap, 0.01)
        vec = {"call": call, "args": args}
        try:
            getattr(piper, call)(*args)
        except (ValueError, OverflowError, struct.error) as e:
            vec["error"] = f"{type(e).__name__}: {e}"
            drain(cap, 0.01)
            out.append(vec)
            continue
        frames = drain(cap)
        for m in frames:
            assert not m.is_extended_id and m.dlc == 8, m
        vec["frames"] = [{"id": f"{m.arbitration_id:03X}", "data": hexs(m.data)} for m in frames]
        if not frames:
            raise SystemExit(f"{call}{tuple(args)} put nothing on the bus")
        out.append(vec)
    return out


def status_fields(s):
    e = s.err_status
    return {
        "ctrl_mode": int(s.ctrl_mode), "ctrl_mode_name": s.ctrl_mode.name,
        "arm_status": int(s.arm_status), "arm_status_name": s.arm_status.name,
        "mode_feed": int(s.mode_feed), "mode_feed_name": s.mode_feed.name,
        "teach_status": int(s.teach_status), "teach_status_name": s.teach_status.name,
        "motion_status": int(s.motion_status), "motion_status_name": s.motion_status.name,
        "trajectory_num": s.trajectory_num,
        "err_code": s.err_code,
        "err_status": dict(vars(e)),
    }


def plain(obj, names):
    return {n: getattr(obj, n) for n in names}


def rx_getter(piper, can_id):
    """(getter returning a fresh snapshot-able object, field extractor) for an id."""
    if can_id == 0x2A1:
        return piper.GetArmStatus, lambda o: status_fields(o.arm_status)
    if 0x2A2 <= can_id <= 0x2A4:
        names = {0x2A2: ["X_axis", "Y_axis"], 0x2A3: ["Z_axis", "RX_axis"], 0x2A4: ["RY_axis", "RZ_axis"]}[can_id]
        return piper.GetArmEndPoseMsgs, lambda o: plain(o.end_pose, names)
    if 0x2A5 <= can_id <= 0x2A7:
        k = (can_id - 0x2A5) * 2 + 1
        names = [f"joint_{k}", f"joint_{k + 1}"]
        return piper.GetArmJointMsgs, lambda o: plain(o.joint_state, names)
    if can_id == 0x2A8:
        def g(o):
            s = o.gripper_state
            d = plain(s, ["grippers_angle", "grippers_effort", "status_code"])
            d["foc_status"] = dict(vars(s.foc_status))
            return d
        return piper.GetArmGripperMsgs, g
    if 0x251 <= can_id <= 0x256:
        m = can_id - 0x250
        return piper.GetArmHighSpdInfoMsgs, lambda o: plain(getattr(o, f"motor_{m}"), ["motor_speed", "current", "pos", "effort"])
    if 0x261 <= can_id <= 0x266:
        m = can_id - 0x260
        def g(o):
            s = getattr(o, f"motor_{m}")
            d = plain(s, ["vol", "foc_temp", "motor_temp", "foc_status_code", "bus_current"])
            d["foc_status"] = dict(vars(s.foc_status))
            return d
        return piper.GetArmLowSpdInfoMsgs, g
    if can_id == 0x473:
        return piper.GetCurrentMotorAngleLimitMaxVel, lambda o: plain(
            o.current_motor_angle_limit_max_vel, ["motor_num", "max_angle_limit", "min_angle_limit", "max_joint_spd"])
    if can_id == 0x47C:
        return piper.GetCurrentMotorMaxAccLimit, lambda o: plain(
            o.current_motor_max_acc_limit, ["joint_motor_num", "max_joint_acc"])
    if can_id == 0x476:
        return piper.GetRespInstruction, lambda o: plain(
            o.instruction_response, ["instruction_index", "is_set_zero_successfully"])
    if can_id == 0x151:
        # The SDK does not decode B5 (installation_pos) of a received 0x151.
        return piper.GetArmModeCtrl, lambda o: plain(
            o.mode_ctrl, ["ctrl_mode", "move_mode", "move_spd_rate_ctrl", "mit_mode", "residence_time"])
    if 0x155 <= can_id <= 0x157:
        k = (can_id - 0x155) * 2 + 1
        names = [f"joint_{k}", f"joint_{k + 1}"]
        return piper.GetArmJointCtrl, lambda o: plain(o.joint_ctrl, names)
    if can_id == 0x159:
        return piper.GetArmGripperCtrl, lambda o: plain(
            o.gripper_ctrl, ["grippers_angle", "grippers_effort", "status_code", "set_zero"])
    raise KeyError(hex(can_id))


# (id, data hex). The first ten are the hand-transcribed RX vectors of
# client/piper/src/vectors.rs (`research_file_rx_vectors`).
RX_CASES = [
    (0x2A1, "0100010000000201"),
    (0x2A2, "0000DEA8FFFFFB2E"),
    (0x2A3, "000347D80002BF1F"),
    (0x2A4, "00014C08FFFEA070"),
    (0x2A5, "00002CC3FFFFD33D"),
    (0x2A6, "FFFEA07000004325"),
    (0x2A7, "FFFFD33D00006FE8"),
    (0x2A8, "00013880FA244100"),
    (0x251, "FC1805DCFFFFCFC7"),
    (0x261, "00F00023284001F4"),
    (0x2A1, "0701050101FF3F3F"),
    (0x2A1, "020F040703090000"),
    (0x2A1, "000E000000002000"),
    (0x2A5, "7FFFFFFF80000000"),
    (0x2A8, "FFFFFFFF7FFF80FF"),
    (0x2A8, "0000000080000000"),
    (0x252, "7FFF7FFF7FFFFFFF"),
    (0x253, "8000800080000000"),
    (0x254, "0001FFFF00000001"),
    (0x255, "03E805DC000186A0"),
    (0x256, "FFFF8001FFFE7960"),
    (0x262, "FFFFFFFFFFFFFFFF"),
    (0x263, "01E0FFF6EC80FFFF"),
    (0x264, "0000000000000000"),
    (0x265, "00FA001E1E400000"),
    (0x266, "00FA7FFF7F40000A"),
    (0x473, "0106D6F92A0BB800"),
    (0x473, "06FFFF80000FA000"),
    (0x47C, "0201F40000000000"),
    (0x47C, "06FFFF0000000000"),
    (0x476, "7101000000000000"),
    (0x476, "7500000000000000"),
    (0x151, "0101640000000000"),
    (0x151, "07051EAD10000000"),
    (0x155, "00002CC3FFFFD33D"),
    (0x156, "FFFEA07000004325"),
    (0x157, "800000007FFFFFFF"),
    (0x159, "0001388003E80100"),
    (0x159, "FFFFFFFF138803AE"),
]


def rx_vectors(piper, cap):
    out = []
    for can_id, data in RX_CASES:
        getter, fields = rx_getter(piper, can_id)
        before = getter().time_stamp
        cap.send(can.Message(arbitration_id=can_id, data=bytes.fromhex(data), is_extended_id=False))
        deadline = time.monotonic() + 2.0
        while getter().time_stamp == before:
            if time.monotonic() > deadline:
                raise SystemExit(f"SDK did not decode {can_id:03X}#{data}")
            time.sleep(0.002)
        time.sleep(0.01)  # every field of the frame is written before time_stamp? be safe.
        out.append({"id": f"{can_id:03X}", "data": data.upper(), "sdk": fields(getter())})
        # Distinct timestamps for the next frame of the same kind.
        time.sleep(0.002)
    # GetArmEnableStatus = bit 6 of each driver's low-speed status byte.
    status = [0x40, 0x00, 0x40, 0x40, 0xBF, 0x40]
    for m, st in enumerate(status, start=1):
        cap.send(can.Message(arbitration_id=0x260 + m, data=bytes([0, 0xF0, 0, 0x20, 0x20, st, 0, 0]), is_extended_id=False))
    time.sleep(0.2)
    enable = {
        "frames": [{"id": f"{0x260 + m:03X}", "data": hexs([0, 0xF0, 0, 0x20, 0x20, st, 0, 0])} for m, st in enumerate(status, 1)],
        "sdk_enable_status": piper.GetArmEnableStatus(),
    }
    return out, enable


FK_CASES = [
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [0.2, 0.2, -0.2, 0.3, -0.2, 0.5],
    [-1.0, 1.5, -1.2, 0.7, 0.9, -2.0],
    [2.6, 3.1, -2.9, -1.7, 1.2, 2.0],
    [0.0, 1.0, -1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 1.5707963267948966, 0.0],
]


def fk_vectors():
    fk = C_PiperForwardKinematics(dh_is_offset=0x01)
    return [{"joints_rad": j, "pose": fk.CalFK(j)[-1]} for j in FK_CASES]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", type=pathlib.Path, default=DEFAULT_OUT)
    args = ap.parse_args()

    piper = C_PiperInterface_V2(CHANNEL, judge_flag=False, can_auto_init=False)
    piper.CreateCanBus(CHANNEL, bustype="virtual", judge_flag=False)
    cap = can.Bus(interface="virtual", channel=CHANNEL)
    piper.ConnectPort(piper_init=False)
    piper.DisableFilterAbnormalData()  # we want the decoder's values, not the interface's outlier filter
    try:
        tx = tx_vectors(piper, cap)
        rx, enable = rx_vectors(piper, cap)
        doc = {
            "generator": "client/scripts/piper/make_vectors.py",
            "piper_sdk": importlib.metadata.version("piper_sdk"),
            "python_can": can.__version__,
            "bus": "python-can virtual",
            "tx": tx,
            "rx": rx,
            "enable_status": enable,
            "fk": fk_vectors(),
        }
    finally:
        piper.DisconnectPort()
        cap.shutdown()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    n_err = sum(1 for v in tx if "error" in v)
    print(f"wrote {args.out}: {len(tx)} tx ({n_err} refused), {len(rx)} rx, {len(doc['fk'])} fk", file=sys.stderr)


if __name__ == "__main__":
    main()
