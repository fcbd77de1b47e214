"""A ground station in pymavlink, the independent MAVLink peer of the simulated Pixhawk's tests.

`tests/sim_pixhawk_pymavlink.rs` runs `SimPixhawkLink` (the Rust simulated Pixhawk on UDP,
bound to 127.0.0.1:PORT) and starts this script against it. The script speaks to it the way
QGroundControl or the bridge would, with pymavlink's own codec, and reports what it saw as JSON
lines on stdout (the Rust test checks them):

  {"event": "thrust_sent", ...}    right after the thrust setpoint went out
  {"event": "result", ...}         everything else, then it exits

Steps: GCS HEARTBEAT at 2 Hz throughout; the autopilot's HEARTBEAT (type, autopilot); a
PARAM_SET of a failsafe parameter answered by PARAM_VALUE in the firmware's encoding (PX4
bytewise, ArduPilot C-cast); arm (COMMAND_ACK, then a HEARTBEAT with the armed flag);
SET_MESSAGE_INTERVAL for ATTITUDE_QUATERNION (100 Hz) and HIGHRES_IMU (50 Hz), their rates
measured over 3 s from the arrival times here; the decoded attitude and IMU; the thrust setpoint
(px4: DO_SET_ACTUATOR with its COMMAND_ACK; ardupilot: RC_CHANNELS_OVERRIDE, which has none).
"""

import argparse
import json
import os
import struct
import sys
import time

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 framing
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402


def emit(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--autopilot", choices=["px4", "ardupilot"], required=True)
    args = ap.parse_args()
    conn = mavutil.mavlink_connection("udpout:127.0.0.1:%d" % args.port, source_system=1,
                                      source_component=191)
    result = {"autopilot": args.autopilot}
    next_hb = [0.0]

    def beat():
        t = time.monotonic()
        if t >= next_hb[0]:
            conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                    mavlink2.MAV_STATE_ACTIVE)
            next_hb[0] = t + 0.5

    def wait(pred, timeout):
        """The first message with pred(msg) within timeout s (heartbeats go on meanwhile)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            beat()
            msg = conn.recv_match(blocking=True, timeout=0.05)
            if msg is not None and msg.get_type() != "BAD_DATA" and pred(msg):
                return msg
        return None

    def of(kind, **fields):
        return lambda m: m.get_type() == kind and all(getattr(m, k) == v for k, v in fields.items())

    hb = wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
              and m.get_srcComponent() == 1, 10.0)
    result["heartbeat"] = None if hb is None else {"type": hb.type, "autopilot": hb.autopilot,
                                                   "armed": bool(hb.base_mode & 128)}

    # A failsafe parameter, in the firmware's encoding.
    if args.autopilot == "px4":
        name, ty, raw = "NAV_DLL_ACT", mavlink2.MAV_PARAM_TYPE_INT32, struct.unpack(
            "<f", struct.pack("<i", 6))[0]
    else:
        name, ty, raw = "SYSID_MYGCS", mavlink2.MAV_PARAM_TYPE_INT16, 1.0
    conn.mav.param_set_send(1, 1, name.encode(), raw, ty)
    pv = wait(of("PARAM_VALUE", param_id=name), 3.0)
    if pv is None:
        result["param"] = None
    else:
        bits = struct.unpack("<i", struct.pack("<f", pv.param_value))[0]
        result["param"] = {"name": name, "value": pv.param_value, "int32_bits": bits,
                           "type": pv.param_type, "count": pv.param_count}

    conn.mav.command_long_send(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    ack = wait(of("COMMAND_ACK", command=mavlink2.MAV_CMD_COMPONENT_ARM_DISARM), 3.0)
    result["arm_ack"] = None if ack is None else ack.result
    armed = wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                 and m.base_mode & 128, 3.0)
    result["armed_heartbeat"] = armed is not None

    acks = []
    for msg_id, us in ((31, 10000.0), (105, 20000.0)):
        conn.mav.command_long_send(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, us,
                                   0, 0, 0, 0, 0)
        a = wait(of("COMMAND_ACK", command=mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL), 3.0)
        acks.append(None if a is None else a.result)
    result["interval_acks"] = acks

    # Rates from the arrival times, after half a second of settling.
    wait(lambda m: False, 0.5)
    times = {"ATTITUDE_QUATERNION": [], "HIGHRES_IMU": []}
    last = {}
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        beat()
        m = conn.recv_match(blocking=True, timeout=0.05)
        if m is not None and m.get_type() in times:
            times[m.get_type()].append(time.monotonic())
            last[m.get_type()] = m

    def rate(ts):
        return (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 else 0.0

    result["attitude_hz"] = rate(times["ATTITUDE_QUATERNION"])
    result["imu_hz"] = rate(times["HIGHRES_IMU"])
    a = last.get("ATTITUDE_QUATERNION")
    result["q"] = None if a is None else [a.q1, a.q2, a.q3, a.q4]
    result["yawspeed"] = None if a is None else a.yawspeed
    i = last.get("HIGHRES_IMU")
    result["acc"] = None if i is None else [i.xacc, i.yacc, i.zacc]
    result["fields_updated"] = None if i is None else i.fields_updated

    # 10 N on every fan: the table point (10 N, command 0.55, PWM 1550 us).
    if args.autopilot == "px4":
        v = 2 * 0.55 - 1
        conn.mav.command_long_send(1, 1, mavlink2.MAV_CMD_DO_SET_ACTUATOR, 0, v, v, v, v,
                                   float("nan"), float("nan"), 0)
        emit({"event": "thrust_sent"})
        t = wait(of("COMMAND_ACK", command=mavlink2.MAV_CMD_DO_SET_ACTUATOR), 3.0)
        result["thrust_ack"] = None if t is None else t.result
    else:
        conn.mav.rc_channels_override_send(1, 1, 1550, 1550, 1550, 1550, 65535, 65535, 65535,
                                           65535, *([65535] * 10))
        emit({"event": "thrust_sent"})
        result["thrust_ack"] = None
    wait(lambda m: False, 0.3)
    result["event"] = "result"
    emit(result)


if __name__ == "__main__":
    main()
