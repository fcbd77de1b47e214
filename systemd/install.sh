#!/usr/bin/env bash
# Installs the Husky Carbon stack as systemd services. Idempotent: run it again after a rebuild.
#
#   systemd/install.sh [--prefix DIR] [--dry-run] [--binary PATH] [--boot hw|sim|none]
#                      [--can-link IFACE=serial:SERIAL|path:PATH]... [--uninstall [--purge]]
#
#   --prefix DIR   install under DIR instead of / (packaging, tests): no user, no group, no
#                  daemon-reload; --boot is done with `systemctl --root DIR`
#   --dry-run      print what would be done, change nothing
#   --binary PATH  the husky binary (default: target/release/husky; build it with
#                  `cargo build --release -p husky`, or for the Jetson with scripts/build-aarch64)
#   --boot WHAT    what starts at boot: hw (husky-hw.target: controller, CAN driver, MAVLink
#                  bridge, recorder), sim (husky-sim.target), none. A first install boots none;
#                  a later run without --boot keeps what is enabled. At boot the controller is
#                  passive until an operator's Stand: nothing stands up or walks on its own.
#   --can-link IFACE=serial:SERIAL | IFACE=path:PATH
#                  give the CAN adapter with this USB serial number (udev ID_SERIAL_SHORT) or
#                  this device path (udev ID_PATH, e.g. platform-c310000.mttcan) the stable name
#                  IFACE (a systemd .link file). Repeat per adapter; kept across later runs.
#                  `udevadm info /sys/class/net/can0` shows both (docs/bring-up.md).
#   --uninstall    remove everything this script installs, the user and the group; a husky.toml
#                  or hil.toml you changed is kept (say --purge to remove it too). Recordings in
#                  /var/lib/husky are never removed.
#
# Installs: the binary (/usr/local/bin/husky); the units and targets (/etc/systemd/system); the
# controller's CPU-affinity drop-in (only if absent: it is yours to edit); the configuration
# /etc/husky/husky.toml and the simulated robot's overlay /etc/husky/hil.toml (never overwriting
# one you changed: the new default goes beside it as husky.toml.new, hil.toml.new); then, from the
# configuration in effect (read with `husky check-config --print`, so the units and the config
# cannot disagree): the serial device the MAVLink bridge may open, the CAN interfaces the driver
# waits for, and one systemd-networkd file per SocketCAN bus with its bit rate
# (/etc/systemd/network/80-husky-IFACE.network); for husky-hil.target's units (simulated robot,
# HIL CAN driver and bridge) the same from hil.toml laid over husky.toml. Also: tmpfiles.d for iceoryx2's
# folder (/tmp/iceoryx2, made at boot for the service user), modules-load.d for SocketCAN, a
# sudoers rule for the `husky` group (`sudo -u husky husky status|top|cmd|estop|echo|hz`), the README
# and the bring-up guide where the units' Documentation= points (/usr/local/share/doc/husky),
# and the system user and group `husky`.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/.." && pwd)
prefix=""
dry=0
binary="$repo/target/release/husky"
boot=""
uninstall=0
purge=0
links=()
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=${2:?--prefix needs a directory}; shift 2 ;;
    --prefix=*) prefix=${1#--prefix=}; shift ;;
    --dry-run) dry=1; shift ;;
    --binary) binary=${2:?--binary needs a path}; shift 2 ;;
    --binary=*) binary=${1#--binary=}; shift ;;
    --boot) boot=${2:?--boot needs hw, sim or none}; shift 2 ;;
    --boot=*) boot=${1#--boot=}; shift ;;
    --can-link) links+=("${2:?--can-link needs IFACE=serial:SERIAL or IFACE=path:PATH}"); shift 2 ;;
    --can-link=*) links+=("${1#--can-link=}"); shift ;;
    --uninstall) uninstall=1; shift ;;
    --purge) purge=1; shift ;;
    -h|--help) sed -n '2,37p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "install.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$boot" in
  ""|hw|sim|none) ;;
  *) echo "install.sh: --boot $boot: want hw, sim or none" >&2; exit 2 ;;
esac
if [ $purge -eq 1 ] && [ $uninstall -eq 0 ]; then
  echo "install.sh: --purge goes with --uninstall" >&2; exit 2
fi
if [ -n "$prefix" ]; then
  prefix=${prefix%/}
fi
bindir=/usr/local/bin
docdir=/usr/local/share/doc/husky
unitdir=/etc/systemd/system
netdir=/etc/systemd/network
conf=/etc/husky/husky.toml
hilconf=/etc/husky/hil.toml
dropin=$unitdir/husky-controller.service.d/cpu-affinity.conf
units=()
for u in "$here"/*.service "$here"/*.target; do units+=("$(basename "$u")"); done
say() { printf '%s\n' "$*"; }
run() { [ $dry -eq 1 ] || "$@"; }
die() { echo "install.sh: $*" >&2; exit 1; }
# systemctl, on the prefix's tree for --prefix (enable/disable only make symlinks there).
sysctl() {
  if [ -n "$prefix" ]; then systemctl --root="$prefix" --quiet "$@"; else systemctl --quiet "$@"; fi
}
# remove FILE (under the prefix) if it is there.
remove() {
  if [ -e "$prefix$1" ] || [ -L "$prefix$1" ]; then
    say "remove $1"
    run rm -f "$prefix$1"
  fi
}
# remove_dir DIR: remove it if it is empty.
remove_dir() {
  if [ -d "$prefix$1" ] && [ -z "$(ls -A "$prefix$1")" ]; then
    say "remove $1/"
    run rmdir "$prefix$1"
  fi
}

# ------------------------------------------------------------------------------- uninstall
if [ $uninstall -eq 1 ]; then
  if [ -d "$prefix$unitdir" ]; then
    for t in husky-hw.target husky-sim.target; do
      if [ -f "$prefix$unitdir/$t" ] && sysctl is-enabled "$t" >/dev/null 2>&1; then
        say "disable $t"
        run sysctl disable "$t"
      fi
    done
  fi
  if [ -z "$prefix" ] && command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
    say "systemctl stop husky.target"
    run systemctl stop husky.target || true
  fi
  for u in "${units[@]}"; do remove "$unitdir/$u"; done
  # The drop-in is yours to edit, but it has no use without the unit.
  remove "$dropin"
  remove_dir "$unitdir/husky-controller.service.d"
  for f in "$prefix$netdir"/80-husky-*.network "$prefix$netdir"/10-husky-*.link; do
    [ -e "$f" ] && remove "${f#"$prefix"}"
  done
  remove /etc/tmpfiles.d/husky.conf
  remove /etc/modules-load.d/husky-can.conf
  remove /etc/sudoers.d/husky
  remove "$docdir/README.md"
  remove "$docdir/bring-up.md"
  remove_dir "$docdir"
  remove "$bindir/husky"
  for c in "$conf" "$hilconf"; do
    remove "$c.new"
    if [ -f "$prefix$c" ] && ! cmp -s "$repo/config/$(basename "$c")" "$prefix$c" && [ $purge -eq 0 ]; then
      say "keep $c (changed locally; --purge removes it)"
    else
      remove "$c"
    fi
  done
  remove_dir /etc/husky
  if [ -z "$prefix" ]; then
    if id husky >/dev/null 2>&1; then say "remove user husky"; run userdel husky; fi
    if getent group husky >/dev/null 2>&1; then say "remove group husky"; run groupdel husky; fi
    if [ -d /tmp/iceoryx2 ]; then say "remove /tmp/iceoryx2/ (iceoryx2's files of the stopped units)"; run rm -rf /tmp/iceoryx2; fi
    [ -d /run/husky ] && { say "remove /run/husky/"; run rm -rf /run/husky; }
    [ -d /var/lib/husky ] && say "keep /var/lib/husky (recordings; remove it by hand)"
    if [ -d /run/systemd/system ]; then
      say "systemctl daemon-reload"
      run systemctl daemon-reload
    fi
  fi
  say "done$([ $dry -eq 1 ] && echo ' (dry run: nothing changed)')"
  exit 0
fi

# --------------------------------------------------------------------------------- install
[ -x "$binary" ] || die "no husky binary at $binary: run 'cargo build --release -p husky' or pass --binary"
for l in "${links[@]}"; do
  [[ "$l" =~ ^[A-Za-z0-9_]{1,15}=(serial|path):[^[:space:]]+$ ]] ||
    { echo "install.sh: --can-link $l: want IFACE=serial:SERIAL or IFACE=path:PATH (IFACE: up to 15 letters, digits, _)" >&2; exit 2; }
done
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
# install_file SRC DEST MODE: copy when missing or different.
install_file() {
  local src=$1 dest=$prefix$2 mode=$3
  if [ -f "$dest" ] && cmp -s "$src" "$dest"; then
    say "unchanged $2"
    return
  fi
  say "install $2"
  run install -D -m "$mode" "$src" "$dest"
}

install_file "$binary" "$bindir/husky" 0755
# install_conf SRC DEST: a configuration file, never overwriting one changed locally (the new
# default goes beside it as DEST.new).
install_conf() {
  local src=$1 dest=$2
  if [ ! -f "$prefix$dest" ]; then
    install_file "$src" "$dest" 0644
  elif cmp -s "$src" "$prefix$dest"; then
    say "unchanged $dest"
  else
    say "keep $dest (changed locally); new defaults in $dest.new"
    install_file "$src" "$dest.new" 0644
  fi
}
install_conf "$repo/config/husky.toml" "$conf"
install_conf "$repo/config/hil.toml" "$hilconf"

# The configuration in effect (defaults + the files), as the services will load it: OUT gets
# `husky check-config --print` of the files given (installed, else the repo's).
effective() {
  local out=$1 what=$2 f src
  shift 2
  local files=()
  for f in "$@"; do
    src=$prefix$f
    [ -f "$src" ] || src=$repo/config/$(basename "$f")
    files+=("$src")
  done
  if ! "$binary" check-config --print "${files[@]}" > "$out" 2> "$tmp/check.err"; then
    cat "$tmp/check.err" >&2
    die "the configuration $what does not validate (or $binary cannot run on this machine): fix it and run again"
  fi
}
effective "$tmp/effective.toml" "$conf" "$conf"
effective "$tmp/effective-hil.toml" "$conf + $hilconf" "$conf" "$hilconf"
# toml_values FILE SECTION KEY: the values of KEY in every [SECTION] / [[SECTION]] table of
# FILE, in order.
toml_values() {
  awk -v sec="$2" -v key="$3" '
    /^\[/ { s = $0; gsub(/^\[+|\]+[[:space:]]*$/, "", s); insec = (s == sec); next }
    insec && $1 == key && $2 == "=" {
      v = $0; sub(/^[^=]*=[[:space:]]*/, "", v); sub(/[[:space:]]*(#.*)?$/, "", v); gsub(/^"|"$/, "", v); print v
    }' "$1"
}

# unit_lines EFFECTIVE DIR: the units' lines that come from the configuration EFFECTIVE, into
# DIR/can_lines, DIR/can_net and DIR/link; sets bus_if, bus_rate, bus_tr and url from it.
unit_lines() {
  local eff=$1 dir=$2
  mkdir -p "$dir"
  mapfile -t bus_if < <(toml_values "$eff" can.bus interface)
  mapfile -t bus_rate < <(toml_values "$eff" can.bus bitrate)
  mapfile -t bus_tr < <(toml_values "$eff" can.bus transport)
  url=$(toml_values "$eff" mavlink url | head -1)
  [ ${#bus_if[@]} -gt 0 ] && [ ${#bus_if[@]} -eq ${#bus_rate[@]} ] && [ ${#bus_if[@]} -eq ${#bus_tr[@]} ] ||
    die "cannot read can.bus[].interface/bitrate/transport from 'husky check-config --print'"
  [ -n "$url" ] || die "cannot read mavlink.url from 'husky check-config --print'"
  local can_lines can_net link udp i dev device host
  can_lines=""
  can_net=""
  udp=0
  for i in "${!bus_if[@]}"; do
    if [ "${bus_tr[$i]}" = socketcan ]; then
      dev="sys-subsystem-net-devices-$(systemd-escape "${bus_if[$i]}").device"
      can_lines+="Wants=$dev"$'\n'"After=$dev"$'\n'
    else
      udp=1
    fi
  done
  [ -n "$can_lines" ] || can_lines="# (none: every bus is udp_multicast)"$'\n'
  if [ $udp -eq 1 ]; then
    can_net="# udp_multicast bus(es) in the config: IPv4 on loopback and multicast only."$'\n'
    can_net+="RestrictAddressFamilies=AF_UNIX AF_CAN AF_INET"$'\n'"IPAddressDeny=any"$'\n'"IPAddressAllow=localhost multicast"$'\n'
  else
    can_net="# socketcan only: no IP."$'\n'"RestrictAddressFamilies=AF_UNIX AF_CAN"$'\n'"IPAddressDeny=any"$'\n'
  fi
  case "$url" in
    serial:*)
      device=${url#serial:}
      device=${device%:*}
      [[ "$device" == /dev/* ]] || die "mavlink.url $url: the serial device must be a /dev path"
      link="# mavlink.url = \"$url\": this serial device only, no network. No PrivateDevices= (0.2):"$'\n'
      link+="# the device ACL below is the protection (a private /dev would not follow a USB re-plug)."$'\n'
      link+="DevicePolicy=closed"$'\n'"DeviceAllow=$device rw"$'\n'
      link+="PrivateNetwork=yes"$'\n'"IPAddressDeny=any"$'\n'"RestrictAddressFamilies=AF_UNIX"$'\n'
      ;;
    udpin:*|udpout:*)
      host=${url#*:}
      host=${host%:*}
      link="# mavlink.url = \"$url\": UDP, no device."$'\n'"PrivateDevices=yes"$'\n'
      link+="RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6"$'\n'
      case "$host" in
        127.*|localhost|::1) link+="IPAddressDeny=any"$'\n'"IPAddressAllow=localhost"$'\n' ;;
        *) link+="# A remote peer ($host): IP stays open (PrivateNetwork= 0.5, IPAddressDeny= 0.2)."$'\n' ;;
      esac
      ;;
    *) die "mavlink.url $url: want serial:DEVICE:BAUD, udpin:HOST:PORT or udpout:HOST:PORT" ;;
  esac
  printf '%s' "$can_lines" > "$dir/can_lines"
  printf '%s' "$can_net" > "$dir/can_net"
  printf '%s' "$link" > "$dir/link"
}

# The simulated robot's units (husky-hil.target) load hil.toml over husky.toml: their lines come
# from that. It must keep every bus on udp_multicast and the link on UDP (husky robot-sim
# refuses anything else); said here, not fatal: the robot's own units do not depend on it.
unit_lines "$tmp/effective-hil.toml" "$tmp/hil"
if printf '%s\n' "${bus_tr[@]}" | grep -qvx udp_multicast || [[ "$url" != udp* ]]; then
  say "warning: $hilconf puts a CAN bus off udp_multicast or mavlink.url ($url) off UDP: husky-hil.target will not start (husky robot-sim refuses it; docs/hil.md)"
fi
# The robot's own units: from husky.toml (bus_if, bus_rate, bus_tr stay set from it below).
unit_lines "$tmp/effective.toml" "$tmp/hw"

# render UNIT > OUT: @BINDIR@ and the lines from the configuration (the HIL units' from
# hil.toml over husky.toml, the others' from husky.toml).
render() {
  local d=$tmp/hw
  case "$(basename "$1")" in husky-hil-*|husky-robot-sim.service) d=$tmp/hil ;; esac
  awk -v bindir="$bindir" -v f1="$d/can_lines" -v f2="$d/can_net" -v f3="$d/link" '
    function cat(f,   l) { while ((getline l < f) > 0) print l; close(f) }
    $0 == "@CAN_INTERFACES@" { cat(f1); next }
    $0 == "@CAN_NETWORK@" { cat(f2); next }
    $0 == "@MAVLINK_LINK@" { cat(f3); next }
    { gsub(/@BINDIR@/, bindir); print }' "$1"
}
for u in "${units[@]}"; do
  render "$here/$u" > "$tmp/$u"
  install_file "$tmp/$u" "$unitdir/$u" 0644
done
if [ -f "$prefix$dropin" ]; then
  say "keep $dropin (yours to edit)"
else
  install_file "$here/husky-controller.service.d/cpu-affinity.conf" "$dropin" 0644
fi

# systemd-networkd: one file per SocketCAN bus, with the config's bit rate.
declare -A want_net=()
for i in "${!bus_if[@]}"; do
  [ "${bus_tr[$i]}" = socketcan ] || continue
  name=80-husky-${bus_if[$i]}.network
  want_net[$name]=1
  {
    echo "# Generated by systemd/install.sh from $conf (can.bus[$i]): brings ${bus_if[$i]} up at"
    echo "# ${bus_rate[$i]} bit/s for the CAN driver. Change the config and run install.sh again."
    echo "[Match]"
    echo "Name=${bus_if[$i]}"
    echo
    echo "[Link]"
    echo "# A CAN link has no address: up with a carrier is all that is wanted."
    echo "RequiredForOnline=no"
    echo
    echo "[CAN]"
    echo "BitRate=${bus_rate[$i]}"
    echo "# Back from bus-off by itself after 100 ms (the driver reports the drives' state)."
    echo "RestartSec=100ms"
  } > "$tmp/$name"
  install_file "$tmp/$name" "$netdir/$name" 0644
done
for f in "$prefix$netdir"/80-husky-*.network; do
  [ -e "$f" ] || continue
  [ -n "${want_net[$(basename "$f")]:-}" ] || remove "${f#"$prefix"}"
done
# Stable names for the CAN adapters (.link files, applied by udev when the adapter appears).
for l in "${links[@]}"; do
  iface=${l%%=*}
  what=${l#*=}
  kind=${what%%:*}
  value=${what#*:}
  {
    echo "# Generated by systemd/install.sh --can-link $l: the CAN adapter with this"
    if [ "$kind" = serial ]; then
      echo "# USB serial number is named $iface, whatever order the kernel finds it in."
      echo "[Match]"
      echo "Type=can"
      echo "Property=ID_SERIAL_SHORT=$value"
    else
      echo "# device path is named $iface, whatever order the kernel finds it in."
      echo "[Match]"
      echo "Type=can"
      echo "Path=$value"
    fi
    echo
    echo "[Link]"
    echo "Name=$iface"
  } > "$tmp/link-$iface"
  install_file "$tmp/link-$iface" "$netdir/10-husky-$iface.link" 0644
done
for f in "$prefix$netdir"/10-husky-*.link; do
  [ -e "$f" ] && say "keep ${f#"$prefix"} (--can-link)"
done
if printf '%s\n' "${bus_tr[@]}" | grep -qx socketcan; then
  printf '%s\n' "# SocketCAN for the Husky CAN driver (systemd/install.sh)." can can_raw > "$tmp/modules"
  install_file "$tmp/modules" /etc/modules-load.d/husky-can.conf 0644
else
  remove /etc/modules-load.d/husky-can.conf
fi

# iceoryx2's folder, made at boot for the service user before anyone else can make it.
cat > "$tmp/tmpfiles" <<'EOF'
# Husky Carbon (systemd/install.sh). iceoryx2 keeps its node and service files under
# /tmp/iceoryx2 (the shared memory itself is in /dev/shm, mode 0600). Whoever makes the folder
# first owns it, mode 0750: made here at boot for the service user `husky`, so neither root nor an
# operator can lock the services out. Group husky may look (read, list); operators use the stack
# through `sudo -u husky husky ...` (/etc/sudoers.d/husky), as iceoryx2 0.10 keeps every file
# owner-only. Emptied at boot (D: a new boot has no live node), never aged while the stack runs (x).
D /tmp/iceoryx2 0750 husky husky -
d /tmp/iceoryx2/nodes 0750 husky husky -
d /tmp/iceoryx2/services 0750 husky husky -
x /tmp/iceoryx2
# The units' RuntimeDirectory= (the plant's pid file), also there for `husky` run by hand.
d /run/husky 0750 husky husky -
EOF
install_file "$tmp/tmpfiles" /etc/tmpfiles.d/husky.conf 0644

# Operators: members of the group husky run the operator commands as the service user.
cat > "$tmp/sudoers" <<EOF
# Husky Carbon (systemd/install.sh): members of the group husky run the operator commands as the
# service user, whose shared memory they use:  sudo -u husky husky status
# (iceoryx2 0.10 makes every file and shared-memory segment owner-only, so group membership alone
# cannot open them).
%husky ALL=(husky) NOPASSWD: $bindir/husky status, $bindir/husky status *, $bindir/husky top, $bindir/husky top *, $bindir/husky cmd *, $bindir/husky estop, $bindir/husky estop *, $bindir/husky echo *, $bindir/husky hz *
EOF
if command -v visudo >/dev/null && ! visudo -cqf "$tmp/sudoers"; then
  die "the sudoers rule does not parse (visudo -c)"
fi
install_file "$tmp/sudoers" /etc/sudoers.d/husky 0440

install_file "$repo/README.md" "$docdir/README.md" 0644
install_file "$repo/docs/bring-up.md" "$docdir/bring-up.md" 0644

if [ -n "$prefix" ]; then
  say "skip user, group and daemon-reload (--prefix)"
else
  if getent group husky >/dev/null 2>&1; then
    say "group husky exists"
  else
    say "create system group husky"
    run groupadd --system husky
  fi
  if id husky >/dev/null 2>&1; then
    say "user husky exists"
  else
    say "create system user husky"
    run useradd --system --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin \
      --gid husky --groups dialout husky
  fi
  # Now, not only at the next boot: /tmp/iceoryx2 and /run/husky for the service user.
  say "systemd-tmpfiles --create /etc/tmpfiles.d/husky.conf"
  run systemd-tmpfiles --create /etc/tmpfiles.d/husky.conf
  if [ -d /run/systemd/system ]; then
    say "systemctl daemon-reload"
    run systemctl daemon-reload
  else
    say "skip daemon-reload (systemd is not running here)"
  fi
fi

# What boots.
enable_boot() {
  local want=$1 t
  for t in husky-hw.target husky-sim.target; do
    local on=0
    if [ $dry -eq 0 ] || [ -f "$prefix$unitdir/$t" ]; then
      sysctl is-enabled "$t" >/dev/null 2>&1 && on=1
    fi
    if [ "$t" = "husky-$want.target" ]; then
      if [ $on -eq 1 ]; then say "boot: $t enabled"; else say "enable $t"; run sysctl enable "$t"; fi
    elif [ $on -eq 1 ]; then
      say "disable $t"
      run sysctl disable "$t"
    fi
  done
}
case "$boot" in
  hw|sim) enable_boot "$boot" ;;
  none) enable_boot none ;;
  "")
    on=""
    for t in husky-hw.target husky-sim.target; do
      if [ -f "$prefix$unitdir/$t" ] && sysctl is-enabled "$t" >/dev/null 2>&1; then on+=" $t"; fi
    done
    say "boot:${on:- nothing} (unchanged; --boot hw|sim|none to choose)"
    ;;
esac
say "done$([ $dry -eq 1 ] && echo ' (dry run: nothing changed)')"
