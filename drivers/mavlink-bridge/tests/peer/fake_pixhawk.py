"""A fake Pixhawk in pymavlink, the independent MAVLink peer of the bridge's tests.

It listens on UDP loopback (port 0: the OS picks one, reported in the first line), acts like an
autopilot (HEARTBEAT with its armed flag, COMMAND_ACK for every COMMAND_LONG, arming on
MAV_CMD_COMPONENT_ARM_DISARM) and reports everything it receives as one JSON line on stdout,
stamped with CLOCK_MONOTONIC ns (the bridge's clock). The Rust test drives it through stdin:

  hb_rate HZ                     our HEARTBEAT rate (0 stops it)
  stream HZ                      ATTITUDE_QUATERNION + HIGHRES_IMU at HZ from the last values (0 stops)
  attitude W X Y Z P Q R         send one ATTITUDE_QUATERNION (body FRD -> NED, rates FRD)
  imu AX AY AZ                   send one HIGHRES_IMU (accelerometer FRD, all fields flagged updated)
  unsigned_attitude ...          as attitude, but never signed
  forged_attitude ...            as attitude, signed with a wrong key
  wrong_system_attitude ...      as attitude, from system 42
  mavlink1_heartbeat             a MAVLink 1 HEARTBEAT
  garbage N                      N random bytes in one datagram
  truncated_attitude ...         an ATTITUDE_QUATERNION cut 5 bytes short
  quit                           print stats and exit
"""

import argparse
import json
import os
import random
import select
import sys
import time

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 framing
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402


def now_ns():
    return time.monotonic_ns()


def finite_or_none(v):
    # JSON has no NaN: a NaN field (DO_SET_ACTUATOR "leave unchanged") is reported as null.
    if isinstance(v, float) and v != v:
        return None
    if isinstance(v, list):
        return [finite_or_none(x) for x in v]
    return v


def emit(obj):
    if "fields" in obj:
        obj["fields"] = {k: finite_or_none(v) for k, v in obj["fields"].items()}
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--key", help="32-byte signing key file: sign ours, require signed")
    ap.add_argument("--arm-result", default="ACCEPTED", help="MAV_RESULT name for ARM_DISARM")
    ap.add_argument("--hb-rate", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = random.Random(args.seed)

    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
    port = conn.port.getsockname()[1]
    key = None
    if args.key:
        with open(args.key, "rb") as f:
            key = f.read()
        # No allow_unsigned_callback: pymavlink rejects unsigned frames itself.
        conn.setup_signing(key, sign_outgoing=True, link_id=7)

    def encoder(system, signing_key):
        m = mavlink2.MAVLink(None, srcSystem=system, srcComponent=1)
        if signing_key is not None:
            m.signing.secret_key = signing_key
            m.signing.sign_outgoing = True
            m.signing.link_id = 9
            m.signing.timestamp = int((time.time() - 1420070400) * 100000)
        return m

    plain = encoder(1, None)
    forger = encoder(1, bytes(32 - i for i in range(32)))
    stranger = encoder(42, key)

    def raw(data):
        # pymavlink's udpin replies to every client it heard from (2.4.50: `clients`).
        for address in conn.clients:
            conn.port.sendto(data, address)

    armed = False
    arm_result = getattr(mavlink2, "MAV_RESULT_" + args.arm_result)
    hb_period = 1.0 / args.hb_rate if args.hb_rate > 0 else None
    stream_period = None
    next_hb = next_stream = time.monotonic()
    att = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    acc = [0.0, 0.0, -9.81]
    bad_data = 0
    pending = b""
    emit({"event": "ready", "port": port})

    def attitude_msg(v):
        return mavlink2.MAVLink_attitude_quaternion_message(
            int(time.monotonic() * 1000) & 0xFFFFFFFF, v[0], v[1], v[2], v[3], v[4], v[5], v[6], [0.0] * 4)

    def imu_msg(a):
        return mavlink2.MAVLink_highres_imu_message(
            int(time.monotonic() * 1e6), a[0], a[1], a[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            1013.0, 0.0, 0.0, 25.0, 0x1FFF, 0)

    def heartbeat():
        base = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        conn.mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base, 0,
                                mavlink2.MAV_STATE_ACTIVE)

    while True:
        t = time.monotonic()
        ready_for_us = len(conn.clients) > 0
        if ready_for_us and hb_period is not None and t >= next_hb:
            heartbeat()
            next_hb = t + hb_period
        if ready_for_us and stream_period is not None and t >= next_stream:
            conn.mav.send(attitude_msg(att))
            conn.mav.send(imu_msg(acc))
            next_stream = t + stream_period
        timeout = 0.002
        r, _, _ = select.select([conn.port, sys.stdin], [], [], timeout)
        if conn.port in r:
            while True:
                try:
                    msg = conn.recv_msg()
                except mavlink2.MAVError as e:
                    bad_data += 1
                    emit({"t_ns": now_ns(), "type": "BAD_DATA", "reason": str(e)})
                    continue
                if msg is None:
                    break
                kind = msg.get_type()
                if kind == "BAD_DATA":
                    bad_data += 1
                    emit({"t_ns": now_ns(), "type": "BAD_DATA", "reason": str(getattr(msg, "reason", ""))})
                    continue
                fields = msg.to_dict()
                fields.pop("mavpackettype", None)
                emit({"t_ns": now_ns(), "type": kind, "src": [msg.get_srcSystem(), msg.get_srcComponent()],
                      "signed": bool(msg.get_signed()), "fields": fields})
                if kind == "COMMAND_LONG":
                    result = mavlink2.MAV_RESULT_ACCEPTED
                    if msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                        result = arm_result
                        if result == mavlink2.MAV_RESULT_ACCEPTED:
                            armed = msg.param1 == 1.0
                            heartbeat()
                    conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent())
        if sys.stdin in r:
            # os.read, not readline: a buffered reader would hide further lines from select().
            chunk = os.read(sys.stdin.fileno(), 65536)
            if not chunk:
                break
            pending += chunk
        quit_now = False
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            words = line.decode().split()
            if not words:
                continue
            cmd, vals = words[0], [float(x) for x in words[1:]]
            if cmd == "quit":
                quit_now = True
                break
            elif cmd == "hb_rate":
                hb_period = 1.0 / vals[0] if vals[0] > 0 else None
            elif cmd == "stream":
                stream_period = 1.0 / vals[0] if vals[0] > 0 else None
            elif cmd == "attitude":
                att = vals
                conn.mav.send(attitude_msg(att))
            elif cmd == "imu":
                acc = vals
                conn.mav.send(imu_msg(acc))
            elif cmd == "unsigned_attitude":
                raw(attitude_msg(vals).pack(plain))
            elif cmd == "forged_attitude":
                raw(attitude_msg(vals).pack(forger))
            elif cmd == "wrong_system_attitude":
                raw(attitude_msg(vals).pack(stranger))
            elif cmd == "truncated_attitude":
                raw(attitude_msg(vals).pack(plain)[:-5])
            elif cmd == "mavlink1_heartbeat":
                hb = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                         0, 0, mavlink2.MAV_STATE_ACTIVE, 3)
                raw(hb.pack(plain, force_mavlink1=True))
            elif cmd == "garbage":
                raw(bytes(rng.randrange(256) for _ in range(int(vals[0]))))
            emit({"t_ns": now_ns(), "event": "done", "cmd": cmd})
        if quit_now:
            break
    signing = conn.mav.signing
    emit({"event": "stats", "bad_data": bad_data, "badsig": signing.badsig_count,
          "goodsig": signing.goodsig_count, "unsigned": signing.unsigned_count, "reject": signing.reject_count})


if __name__ == "__main__":
    main()
