#!/usr/bin/env bash
# Installs the Husky Carbon stack as systemd services. Idempotent: run it again after a rebuild.
#
#   systemd/install.sh [--prefix DIR] [--dry-run] [--binary PATH]
#
#   --prefix DIR   install under DIR instead of / (for packaging and tests; no user, no reload)
#   --dry-run      print what would be done, change nothing
#   --binary PATH  the husky binary (default: target/release/husky; build it with
#                  `cargo build --release -p husky`)
#
# Installs: the binary (/usr/local/bin/husky), the units and targets (/etc/systemd/system), the
# controller's CPU-affinity drop-in (only if absent: it is yours to edit), the CAN interface
# networkd files (/etc/systemd/network), the configuration /etc/husky/husky.toml (never
# overwriting one you changed: the new default goes beside it as husky.toml.new), and the system
# user `husky` that every unit runs as (iceoryx2's shared memory is owner-only).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/.." && pwd)
prefix=""
dry=0
binary="$repo/target/release/husky"
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=${2:?--prefix needs a directory}; shift 2 ;;
    --prefix=*) prefix=${1#--prefix=}; shift ;;
    --dry-run) dry=1; shift ;;
    --binary) binary=${2:?--binary needs a path}; shift 2 ;;
    --binary=*) binary=${1#--binary=}; shift ;;
    -h|--help) sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "install.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
if [ -n "$prefix" ]; then
  prefix=${prefix%/}
fi
if [ ! -x "$binary" ]; then
  echo "install.sh: no husky binary at $binary: run 'cargo build --release -p husky' or pass --binary" >&2
  exit 1
fi
bindir=/usr/local/bin
say() { printf '%s\n' "$*"; }
# install_file SRC DEST MODE: copy when missing or different.
install_file() {
  local src=$1 dest=$prefix$2 mode=$3
  if [ -f "$dest" ] && cmp -s "$src" "$dest"; then
    say "unchanged $2"
    return
  fi
  say "install $2"
  if [ $dry -eq 0 ]; then
    install -D -m "$mode" "$src" "$dest"
  fi
}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

install_file "$binary" "$bindir/husky" 0755
for unit in "$here"/*.service "$here"/*.target; do
  name=$(basename "$unit")
  sed "s|@BINDIR@|$bindir|g" "$unit" > "$tmp/$name"
  install_file "$tmp/$name" "/etc/systemd/system/$name" 0644
done
dropin=/etc/systemd/system/husky-controller.service.d/cpu-affinity.conf
if [ -f "$prefix$dropin" ]; then
  say "keep $dropin (yours to edit)"
else
  install_file "$here/husky-controller.service.d/cpu-affinity.conf" "$dropin" 0644
fi
for net in "$here"/*.network; do
  install_file "$net" "/etc/systemd/network/$(basename "$net")" 0644
done
conf=/etc/husky/husky.toml
if [ ! -f "$prefix$conf" ]; then
  install_file "$repo/config/husky.toml" "$conf" 0644
elif cmp -s "$repo/config/husky.toml" "$prefix$conf"; then
  say "unchanged $conf"
else
  say "keep $conf (changed locally); new defaults in $conf.new"
  install_file "$repo/config/husky.toml" "$conf.new" 0644
fi

if [ -n "$prefix" ]; then
  say "skip user and systemctl (--prefix)"
else
  if id husky >/dev/null 2>&1; then
    say "user husky exists"
  else
    say "create system user husky"
    [ $dry -eq 0 ] && useradd --system --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin --groups dialout husky
  fi
  say "systemctl daemon-reload"
  [ $dry -eq 0 ] && systemctl daemon-reload
fi
say "done$([ $dry -eq 1 ] && echo ' (dry run: nothing changed)')"
