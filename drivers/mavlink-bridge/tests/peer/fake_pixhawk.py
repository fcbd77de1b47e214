"""A fake Pixhawk in pymavlink, the independent MAVLink peer of the bridge's tests.

It listens on UDP loopback (port 0: the OS picks one, reported in the first line), acts like an
autopilot (HEARTBEAT with its armed flag, COMMAND_ACK for every COMMAND_LONG, arming on
MAV_CMD_COMPONENT_ARM_DISARM) and reports everything it receives as one JSON line on stdout,
stamped with CLOCK_MONOTONIC ns (the bridge's clock).

It also models what the real autopilot does with its fan outputs when the bridge goes silent
(`--autopilot`, docs/mavlink-bridge.md), from its own parameter table, which it serves over the
MAVLink parameter protocol (PARAM_SET / PARAM_REQUEST_READ answered with PARAM_VALUE; PX4 encodes
integers bytewise, ArduPilot C-cast; `--params readonly` keeps its values, `--params ignore`
never answers):
- px4: MAV_CMD_DO_SET_ACTUATOR sets "Peripheral via Actuator Set" outputs that keep their value
  with no timeout. The data-link-loss failsafe watches GCS heartbeats (MAV_TYPE_GCS): with
  NAV_DLL_ACT = 6 (Disarm) it disarms COM_DL_LOSS_T + COM_FAIL_ACT_T s after the last one;
  disarmed, the outputs are at their disarmed value (fans off) unless COM_PREARM_MODE = 2.
- ardupilot: RC_CHANNELS_OVERRIDE sets RC channels (output n follows RC channel n, as with
  SERVOn_FUNCTION = RCINnScaled). With no RC receiver the channel keeps the last override after
  RC_OVERRIDE_TIME (0 disables overrides). With FS_THR_ENABLE != 0 the RC failsafe starts 1 s after
  the last override; then the outputs in SERVO_RC_FS_MSK go to trim (fans off), and it disarms.
Each change of the fan outputs is reported: {"event": "fans", "zero": bool, "armed": bool, ...}.

The Rust test drives it through stdin:

  hb_rate HZ                     our HEARTBEAT rate (0 stops it)
  acks 0|1                       stop (0) or resume (1) answering COMMAND_LONG (no ARM_DISARM is executed)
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
import struct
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


MAV_TYPE_GCS = 6
INT_TYPES = (1, 2, 3, 4, 5, 6)  # MAV_PARAM_TYPE_UINT8 .. INT32
REAL32 = 9


class Autopilot:
    """The parameters and the fan outputs of a PX4 or ArduPilot autopilot (see the module doc)."""

    def __init__(self, kind, overrides):
        self.kind = kind
        if kind == "px4":
            # (MAV_PARAM_TYPE, firmware default)
            self.params = {"NAV_DLL_ACT": [6, 0], "COM_DL_LOSS_T": [6, 10], "COM_DLL_EXCEPT": [6, 0],
                           "COM_FAIL_ACT_T": [REAL32, 5.0], "COM_PREARM_MODE": [6, 1]}
        else:
            self.params = {"SYSID_MYGCS": [4, 255], "RC_OVERRIDE_TIME": [REAL32, 3.0],
                           "FS_THR_ENABLE": [2, 1], "SERVO_RC_FS_MSK": [6, 0]}
        for o in overrides:
            name, value = o.split("=")
            ty = self.params[name][0]
            self.params[name][1] = float(value) if ty == REAL32 else int(value)
        self.actuator = [None] * 6       # px4: actuator set outputs, -1..1
        self.last_gcs_hb = None          # px4: CLOCK_MONOTONIC s of the last GCS heartbeat
        self.rc = [None] * 18            # ardupilot: radio_in per channel, PWM
        self.last_override = None
        self.rc_failsafe = False
        self.failsafe_what = ""

    def p(self, name):
        return self.params[name][1]

    def encode(self, ty, v):
        if self.kind == "px4" and ty in INT_TYPES:
            # PX4: MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, the int's bytes in the float field.
            return struct.unpack("<f", struct.pack("<i", int(v)))[0]
        return float(v)

    def set(self, name, raw):
        ty = self.params[name][0]
        if ty == REAL32:
            self.params[name][1] = float(raw)
        elif self.kind == "px4":
            self.params[name][1] = struct.unpack("<i", struct.pack("<f", raw))[0]
        else:
            self.params[name][1] = int(round(raw))

    def on_message(self, msg, kind):
        t = time.monotonic()
        if kind == "HEARTBEAT" and msg.type == MAV_TYPE_GCS:
            self.last_gcs_hb = t
        elif kind == "COMMAND_LONG" and msg.command == mavlink2.MAV_CMD_DO_SET_ACTUATOR:
            for i, v in enumerate([msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                                   msg.param6]):
                if v == v:  # NaN: leave unchanged
                    self.actuator[i] = v
        elif kind == "RC_CHANNELS_OVERRIDE" and self.kind == "ardupilot":
            if msg.get_srcSystem() != self.p("SYSID_MYGCS") or self.p("RC_OVERRIDE_TIME") == 0:
                return
            self.last_override = t
            self.rc_failsafe = False
            for i in range(18):
                v = getattr(msg, "chan%d_raw" % (i + 1))
                if v != 65535:
                    self.rc[i] = None if v == 0 else v

    def failsafe(self, armed):
        """True when the failsafe disarms now."""
        t = time.monotonic()
        if self.kind == "px4":
            limit = self.p("COM_DL_LOSS_T") + self.p("COM_FAIL_ACT_T")
            lost = self.last_gcs_hb is not None and t - self.last_gcs_hb > limit
            if armed and lost and self.p("NAV_DLL_ACT") == 6:
                self.failsafe_what = "px4: data link lost, NAV_DLL_ACT = 6: disarm"
                return True
            return False
        if (self.p("FS_THR_ENABLE") != 0 and self.last_override is not None
                and not self.rc_failsafe and t - self.last_override > 1.0):
            self.rc_failsafe = True
            self.failsafe_what = "ardupilot: RC failsafe (no RC input for 1 s): trim, disarm"
            return armed
        return False

    def fans(self, armed):
        """(all fans off, outputs): px4 outputs -1..1 (None: disarmed value), ardupilot PWM."""
        if self.kind == "px4":
            live = armed or self.p("COM_PREARM_MODE") == 2
            out = tuple(v if live else None for v in self.actuator)
            return all(v is None or v <= -1.0 for v in out), out
        mask = self.p("SERVO_RC_FS_MSK")
        out = tuple(1000 if (self.rc_failsafe and mask & (1 << i)) else v
                    for i, v in enumerate(self.rc))
        return all(v is None or v <= 1000 for v in out), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--key", help="32-byte signing key file: sign ours, require signed")
    ap.add_argument("--arm-result", default="ACCEPTED", help="MAV_RESULT name for ARM_DISARM")
    ap.add_argument("--hb-rate", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    ap.add_argument("--params", choices=["normal", "readonly", "ignore"], default="normal",
                    help="answer PARAM_SET (normal), answer with the old value (readonly), or never")
    ap.add_argument("--param", action="append", default=[], help="NAME=VALUE initial value")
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

    fw = Autopilot(args.autopilot, args.param)
    acks = True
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

    last_fans = None

    def report_fans():
        nonlocal last_fans, armed
        if fw.failsafe(armed):
            armed = False
            emit({"t_ns": now_ns(), "event": "failsafe", "what": fw.failsafe_what})
            heartbeat()
        state = fw.fans(armed)
        if state != last_fans:
            last_fans = state
            emit({"t_ns": now_ns(), "event": "fans", "zero": state[0], "armed": armed,
                  "outputs": list(state[1])})

    def param_value(name):
        ty, v = fw.params[name]
        index = sorted(fw.params).index(name)
        conn.mav.param_value_send(name.encode(), fw.encode(ty, v), ty, len(fw.params), index)

    while True:
        report_fans()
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
                fw.on_message(msg, kind)
                if kind in ("PARAM_SET", "PARAM_REQUEST_READ") and args.params != "ignore":
                    name = msg.param_id
                    if kind == "PARAM_REQUEST_READ" and msg.param_index >= 0:
                        names = sorted(fw.params)
                        name = names[msg.param_index] if msg.param_index < len(names) else None
                    if name in fw.params:
                        if kind == "PARAM_SET" and args.params == "normal":
                            fw.set(name, msg.param_value)
                        param_value(name)
                if kind == "COMMAND_LONG" and acks:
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
            elif cmd == "acks":
                acks = vals[0] != 0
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
          "goodsig": signing.goodsig_count, "unsigned": signing.unsigned_count, "reject": signing.reject_count,
          "params": {k: v[1] for k, v in fw.params.items()}, "armed": armed})


if __name__ == "__main__":
    main()
