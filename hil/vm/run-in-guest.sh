#!/usr/bin/env bash
# Run a command inside a throw-away virtme-ng guest (QEMU, TCG) whose kernel
# has SocketCAN, with vcan0 and vcan1 up, and return its output and exit code.
#
#   run-in-guest.sh [--rwdir DIR]... [--overlay DIR]... [--memory 1G]
#                   [--cpus 1] [--timeout 600] [--results DIR] [--keep]
#                   [--hostfwd HOSTADDR:HOSTPORT-GUESTADDR:GUESTPORT]...
#                   [--serial HOSTADDR:HOSTPORT-NAME]...
#                   [--show-console] [--verbose] -- CMD...
#
# One vCPU by default: under TCG a second one mostly competes with QEMU's
# own 9p thread for the host's cores (measured slower on a 2-core host).
#
# The guest sees the host's filesystem; writes reach the host only in the
# --rwdir folders (elsewhere they are discarded, or refused as read-only
# outside the vng overlays when fastfs is off; --overlay DIR then makes DIR
# writable, changes thrown away at exit). CMD runs as
# root in the host's current directory, with the host's PATH, VIRTUAL_ENV,
# PYTHON*, PYENV_*, TWMR_*, PYTEST_*, COV_CORE_*, COVERAGE_*, LANG, LC_*, TZ,
# CC, CFLAGS, LDFLAGS, CI, plus any names listed in TWMR_VM_ENV, and with
# TWMR_IN_GUEST=1. Its stdout/stderr are printed after the guest exits (the
# kernel console goes to <results>/console.log, shown only on failure).
# With "fastfs" (default; TWMR_VM_FASTFS=0 turns it off) the guest sees the
# host tree through a cached 9p mount under a throw-away overlay: everything
# is writable, and everything outside the --rwdir folders is discarded.
#
# --hostfwd forwards a TCP port of the host to the guest (QEMU's user-mode
# networking, hostfwd): QEMU listens on HOSTADDR:HOSTPORT here and connects
# to GUESTADDR:GUESTPORT in the guest. The guest then has one NIC, up, with
# GUESTADDR/24 (which must be in QEMU's user network 10.0.2.0/24; 10.0.2.15
# is its usual guest address), and no route out: the network is restricted
# (restrict=on), so the guest reaches nothing and only the forwarded ports
# reach it. Without --hostfwd the guest has no network at all.
#
# --serial gives the guest a virtio-serial port named NAME whose other end is
# a TCP socket QEMU listens on at HOSTADDR:HOSTPORT here (one connection at a
# time); in the guest it is /sys/class/virtio-ports/*/name == NAME, device
# /dev/vportNpM. No network stack on either side: a byte stream between a
# host client and a guest program (hil/vm/canserver --serial NAME).
#
# Exit status: CMD's exit status, or 125 when the guest did not report one
# (boot failure, timeout, vcan setup failure, bad usage); 128+N on signal N.
#
# Environment: TWMR_VM_KERNEL (path of a vmlinuz; default: newest kernel in
# TWMR_VM_CACHE, default /var/cache/twmr-vm), TWMR_VNG (path of vng), PYTHON.
# Run hil/vm/install.sh once first.
set -euo pipefail

prog="twmr-vm"
die() { printf '%s: %s\n' "$prog" "$*" >&2; exit 125; }

# ============================================================ guest stage ====
# Invoked by the guest as: bash run-in-guest.sh --in-guest RESULTS
if [[ "${1:-}" == "--in-guest" ]]; then
    res="$2"
    uptime_s() { cut -d' ' -f1 /proc/uptime; }
    # Everything this stage says goes to setup.log; CMD's streams go to files.
    exec 3>>"$res/setup.log"
    {
        printf 'guest_start_uptime=%s\n' "$(uptime_s)"
    } >"$res/timing"
    fail_setup() {
        printf '%s\n' "$*" >&3
        printf '%s\n' "$*" >"$res/setup-failed.tmp" && mv "$res/setup-failed.tmp" "$res/setup-failed"
        exit 0
    }
    export PATH="/usr/sbin:/usr/bin:/sbin:/bin:$PATH"
    modprobe vcan >&3 2>&1 || fail_setup "modprobe vcan failed (kernel $(uname -r))"
    for ch in vcan0 vcan1; do
        if [[ ! -e "/sys/class/net/$ch" ]]; then
            ip link add dev "$ch" type vcan >&3 2>&1 || fail_setup "ip link add dev $ch type vcan failed"
        fi
        ip link set up "$ch" >&3 2>&1 || fail_setup "ip link set up $ch failed"
    done
    # The forwarded ports' NIC (--hostfwd): found by the MAC the host stage gave it.
    if [[ -s "$res/net" ]]; then
        read -r mac addr <"$res/net"
        modprobe virtio_net >&3 2>&1 || fail_setup "modprobe virtio_net failed (kernel $(uname -r))"
        nic=""
        for _ in $(seq 50); do
            for d in /sys/class/net/*; do
                if [[ "$(cat "$d/address" 2>/dev/null)" == "$mac" ]]; then nic="$(basename -- "$d")"; fi
            done
            [[ -n "$nic" ]] && break
            sleep 0.1
        done
        [[ -n "$nic" ]] || fail_setup "no network interface with MAC $mac (virtio-net) in the guest"
        ip link set up lo >&3 2>&1 || fail_setup "ip link set up lo failed"
        ip addr add "$addr/24" dev "$nic" >&3 2>&1 || fail_setup "ip addr add $addr/24 dev $nic failed"
        ip link set up "$nic" >&3 2>&1 || fail_setup "ip link set up $nic failed"
        printf 'network: %s %s/24 (forwarded ports only)\n' "$nic" "$addr" >&3
    fi
    if [[ -s "$res/serial" ]]; then
        modprobe virtio_console >&3 2>&1 || fail_setup "modprobe virtio_console failed (kernel $(uname -r))"
        for _ in $(seq 50); do
            [[ "$(cat /sys/class/virtio-ports/*/name 2>/dev/null | wc -l)" -ge "$(wc -l <"$res/serial")" ]] && break
            sleep 0.1
        done
        printf 'serial ports: %s\n' "$(cat /sys/class/virtio-ports/*/name 2>/dev/null | tr '\n' ' ')" >&3
    fi
    # Fast file system: vng's root is 9p without caching, so every stat/open/
    # read is a round trip to QEMU, which makes Python imports crawl. The host
    # stage also exports / as 9p tag twmr_root; we mount that with
    # cache=loose, put a throw-away overlay on top, bind the real guest's
    # /proc, /sys, /dev and the --rwdir folders into it, and chroot there.
    # (Host files changed during the run may then look stale in the guest.)
    # Any failure falls back to the plain vng root.
    prefix=()
    fastfs() {
        local r=/run/twmr d
        mkdir -p "$r/lower" "$r/upper" "$r/work" "$r/root" || return 1
        mount -t 9p -o ro,trans=virtio,version=9p2000.L,cache=loose,msize=512000 \
            twmr_root "$r/lower" || return 1
        mount -t overlay overlay -o "lowerdir=$r/lower,upperdir=$r/upper,workdir=$r/work" \
            "$r/root" || return 1
        for d in /proc /sys /dev; do mount --rbind "$d" "$r/root$d" || return 1; done
        mount -t tmpfs tmpfs "$r/root/run" || return 1
        while IFS= read -r d; do
            [[ -n "$d" ]] || continue
            mkdir -p "$r/root$d" && mount --bind "$d" "$r/root$d" || return 1
        done <"$res/rwdirs"
        prefix=(chroot "$r/root")
    }
    if [[ "$(cat "$res/fastfs")" == 1 ]]; then
        if fastfs >&3 2>&1; then
            printf 'fastfs: on\n' >&3
        else
            printf 'fastfs: setup failed, using the plain 9p root\n' >&3
        fi
    fi
    cwd="$(cat "$res/cwd")"
    [[ -d "${prefix[1]:-}$cwd" ]] \
        || fail_setup "no folder $cwd inside the guest (is it under /run or /var/cache, which the guest replaces?)"
    printf 'cmd_start_uptime=%s\n' "$(uptime_s)" >>"$res/timing"
    # Host environment, working directory and command, in a fresh bash (inside
    # the chroot when fastfs is on).
    set +e
    # shellcheck disable=SC2016 # expanded by the inner bash
    "${prefix[@]}" /bin/bash -c '
        set -e
        . "$1/env.sh"
        export PATH="$PATH:/usr/sbin:/sbin" TWMR_IN_GUEST=1
        cd -- "$(cat "$1/cwd")"
        mapfile -d "" -t cmd <"$1/argv"
        set +e
        "${cmd[@]}" </dev/null >"$1/stdout" 2>"$1/stderr"
        echo $? >"$1/rc.tmp"' twmr-guest "$res" >&3 2>&3
    set -e
    printf 'cmd_end_uptime=%s\n' "$(uptime_s)" >>"$res/timing"
    [[ -s "$res/rc.tmp" ]] || fail_setup "the command wrapper did not run (bad env.sh or cwd?)"
    mv "$res/rc.tmp" "$res/rc"
    sync
    exit 0
fi

# ============================================================= host stage ====
here="$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")" && pwd)"
self="$here/$(basename -- "${BASH_SOURCE[0]}")"
repo="$(cd -- "$here/../.." && pwd)"
cache="${TWMR_VM_CACHE:-/var/cache/twmr-vm}"

usage() {
    sed -n '2,/^set -euo/p' "$self" | sed '$d; s/^# \{0,1\}//' >&2
    exit 125
}

rwdirs=()
overlays=()
hostfwds=()
serials=()
memory="1G"
cpus="1"
timeout_s="600"
results=""
keep=0
show_console=0
verbose=0
while [[ $# -gt 0 ]]; do
    case "$1" in
        --rwdir) [[ $# -ge 2 ]] || usage; rwdirs+=("$2"); shift 2 ;;
        --rwdir=*) rwdirs+=("${1#*=}"); shift ;;
        --overlay) [[ $# -ge 2 ]] || usage; overlays+=("$2"); shift 2 ;;
        --overlay=*) overlays+=("${1#*=}"); shift ;;
        --memory) [[ $# -ge 2 ]] || usage; memory="$2"; shift 2 ;;
        --memory=*) memory="${1#*=}"; shift ;;
        --cpus) [[ $# -ge 2 ]] || usage; cpus="$2"; shift 2 ;;
        --cpus=*) cpus="${1#*=}"; shift ;;
        --timeout) [[ $# -ge 2 ]] || usage; timeout_s="$2"; shift 2 ;;
        --timeout=*) timeout_s="${1#*=}"; shift ;;
        --results) [[ $# -ge 2 ]] || usage; results="$2"; shift 2 ;;
        --results=*) results="${1#*=}"; shift ;;
        --hostfwd) [[ $# -ge 2 ]] || usage; hostfwds+=("$2"); shift 2 ;;
        --hostfwd=*) hostfwds+=("${1#*=}"); shift ;;
        --serial) [[ $# -ge 2 ]] || usage; serials+=("$2"); shift 2 ;;
        --serial=*) serials+=("${1#*=}"); shift ;;
        --keep) keep=1; shift ;;
        --show-console) show_console=1; shift ;;
        --verbose|-v) verbose=1; shift ;;
        -h|--help) usage ;;
        --) shift; break ;;
        *) printf '%s: unknown option %s (did you forget -- before the command?)\n' "$prog" "$1" >&2; usage ;;
    esac
done
[[ $# -gt 0 ]] || { printf '%s: no command given\n' "$prog" >&2; usage; }
[[ "$timeout_s" =~ ^[0-9]+([.][0-9]+)?$ ]] || die "--timeout wants seconds, got '$timeout_s'"
note() { if [[ "$verbose" -eq 1 ]]; then printf '%s: %s\n' "$prog" "$*" >&2; fi; }
# --hostfwd: dotted IPv4 addresses (QEMU's hostfwd takes no names), ports 1-65535, one guest address.
ipv4='(25[0-5]|2[0-4][0-9]|1[0-9][0-9]|[1-9]?[0-9])([.](25[0-5]|2[0-4][0-9]|1[0-9][0-9]|[1-9]?[0-9])){3}'
port_re='([1-9][0-9]{0,3}|[1-5][0-9]{4}|6[0-4][0-9]{3}|65[0-4][0-9]{2}|655[0-2][0-9]|6553[0-5])'
guest_addr=""
for f in "${hostfwds[@]}"; do
    [[ "$f" =~ ^($ipv4):$port_re-($ipv4):$port_re$ ]] \
        || die "--hostfwd wants HOSTADDR:HOSTPORT-GUESTADDR:GUESTPORT (IPv4 addresses, ports 1-65535), got '$f'"
    g="${f#*-}"
    g="${g%:*}"
    [[ "$g" == 10.0.2.* && "$g" != 10.0.2.0 && "$g" != 10.0.2.2 && "$g" != 10.0.2.3 && "$g" != 10.0.2.255 ]] \
        || die "--hostfwd: the guest address must be a free address of QEMU's user network 10.0.2.0/24 (e.g. 10.0.2.15), got '$g'"
    [[ -z "$guest_addr" || "$guest_addr" == "$g" ]] || die "--hostfwd: one guest address for all forwards, got $guest_addr and $g"
    guest_addr="$g"
done
# --serial: an IPv4 address and port here, a port name of letters, digits, '.', '_' and '-', each once.
serial_names=" "
for f in "${serials[@]}"; do
    [[ "$f" =~ ^($ipv4):$port_re-([A-Za-z0-9._-]{1,60})$ ]] \
        || die "--serial wants HOSTADDR:HOSTPORT-NAME (an IPv4 address, a port 1-65535, a name of letters, digits, '.', '_', '-'), got '$f'"
    n="${f#*-}"
    [[ "$serial_names" != *" $n "* ]] || die "--serial: the port name $n is given twice"
    serial_names+="$n "
done

# ---- kernel
if [[ -n "${TWMR_VM_KERNEL:-}" ]]; then
    vmlinuz="$TWMR_VM_KERNEL"
else
    vmlinuz=""
    best=""
    for marker in "$cache"/*/.complete; do
        [[ -e "$marker" ]] || continue
        rel="$(basename -- "$(dirname -- "$marker")")"
        if [[ -z "$best" ]] || [[ "$(printf '%s\n%s\n' "$best" "$rel" | sort -V | tail -n1)" == "$rel" ]]; then
            best="$rel"
        fi
    done
    [[ -n "$best" ]] && vmlinuz="$cache/$best/boot/vmlinuz-$best"
fi
[[ -n "$vmlinuz" && -r "$vmlinuz" ]] \
    || die "no guest kernel found (looked in ${TWMR_VM_KERNEL:-$cache}); run $here/install.sh first"

# ---- vng
find_vng() {
    local py d
    if [[ -n "${TWMR_VNG:-}" ]]; then printf '%s' "$TWMR_VNG"; return; fi
    if [[ -n "${PYTHON:-}" ]]; then
        py="$PYTHON"
    elif [[ -x "$repo/.venv/bin/vng" ]]; then
        printf '%s' "$repo/.venv/bin/vng"; return
    else
        py="python3"
    fi
    d="$("$py" -c 'import sysconfig; print(sysconfig.get_path("scripts"))' 2>/dev/null || true)"
    if [[ -n "$d" && -x "$d/vng" ]]; then printf '%s' "$d/vng"; return; fi
    command -v vng || true
}
vng="$(find_vng)"
[[ -n "$vng" && -x "$vng" ]] || die "vng (virtme-ng) not found; run $here/install.sh first"

# ---- results folder (must be visible to the guest: a --rwdir)
if [[ -n "$results" ]]; then
    mkdir -p -- "$results"
    results="$(cd -- "$results" && pwd)"
    rm -f -- "$results/rc" "$results/rc.tmp" "$results/setup-failed" "$results/setup.log" \
        "$results/stdout" "$results/stderr" "$results/timing" "$results/net" "$results/serial"
    keep=1
else
    results="$(mktemp -d "${TMPDIR:-/tmp}/twmr-vm.XXXXXX")"
fi
# vng glues its options into one shell string: no blanks in these paths.
for d in "$results" "${rwdirs[@]}" "${overlays[@]}" "$PWD" "$self"; do
    [[ "$d" != *[[:space:]]* ]] || die "path with blanks is not supported by vng: '$d'"
done
for d in "${rwdirs[@]}" "${overlays[@]}"; do
    [[ -d "$d" ]] || die "not a folder: $d"
done

# ---- environment, cwd and argv for the guest stage
pass_env() {
    case "$1" in
        PATH|VIRTUAL_ENV|LANG|LANGUAGE|TZ|CC|CXX|CFLAGS|CXXFLAGS|LDFLAGS|CI|NO_COLOR|FORCE_COLOR) return 0 ;;
        PYTHON*|PYENV_*|TWMR_*|PYTEST_*|COV_CORE_*|COVERAGE_*|LC_*) return 0 ;;
    esac
    local n
    for n in ${TWMR_VM_ENV:-}; do [[ "$1" == "$n" ]] && return 0; done
    return 1
}
{
    while IFS= read -r name; do
        [[ "$name" == TWMR_IN_GUEST ]] && continue
        if pass_env "$name"; then
            printf 'export %s=%q\n' "$name" "${!name}"
        fi
    done < <(compgen -e)
} >"$results/env.sh"
printf '%s' "$PWD" >"$results/cwd"
printf '%s\0' "$@" >"$results/argv"
abs_rwdirs=("$results")
for d in "${rwdirs[@]}"; do abs_rwdirs+=("$(cd -- "$d" && pwd)"); done
printf '%s\n' "${abs_rwdirs[@]}" >"$results/rwdirs"
if [[ "${TWMR_VM_FASTFS:-1}" == 0 ]]; then echo 0; else echo 1; fi >"$results/fastfs"
# The forwarded ports' NIC: a fixed, locally administered MAC by which the guest stage finds it.
net_mac="52:54:00:74:77:01"
if [[ -n "$guest_addr" ]]; then printf '%s %s\n' "$net_mac" "$guest_addr" >"$results/net"; fi
for f in "${serials[@]}"; do printf '%s\n' "${f#*-}"; done >"$results/serial"

# ---- boot
vng_args=(--run "$vmlinuz" --disable-kvm --force-9p --memory "$memory" --verbose)
[[ "$cpus" =~ ^[1-9][0-9]*$ ]] || die "--cpus wants a count, got '$cpus'"
vng_args+=(--cpus "$cpus")
for d in "${abs_rwdirs[@]}"; do vng_args+=(--rwdir "$d"); done
for d in "${overlays[@]}"; do vng_args+=(--overlay-rwdir "$(cd -- "$d" && pwd)"); done
vng_args+=(--exec "bash $self --in-guest $results")
# A second, cacheable export of / for the guest's fastfs (see the guest
# stage). vng wants --qemu-opts last.
qemu_opts="-virtfs local,path=/,mount_tag=twmr_root,security_model=none,readonly=on,multidevs=remap"
if [[ -n "$guest_addr" ]]; then
    netdev="user,id=twmrnet,restrict=on"
    for f in "${hostfwds[@]}"; do netdev+=",hostfwd=tcp:$f"; done
    qemu_opts+=" -netdev $netdev -device virtio-net-pci,netdev=twmrnet,mac=$net_mac"
fi
if [[ ${#serials[@]} -gt 0 ]]; then
    qemu_opts+=" -device virtio-serial-pci"
    i=0
    for f in "${serials[@]}"; do
        hp="${f%%-*}"
        qemu_opts+=" -chardev socket,id=twmrser$i,host=${hp%:*},port=${hp##*:},server=on,wait=off,nodelay=on"
        qemu_opts+=" -device virtserialport,chardev=twmrser$i,name=${f#*-}"
        i=$((i + 1))
    done
fi
vng_args+=(--qemu-opts="$qemu_opts")

note "kernel $vmlinuz"
note "results $results"
t0="$(date +%s.%N)"
# timeout(1) runs vng in its own process group, out of reach of a terminal's
# Ctrl-C; so forward INT/TERM/HUP to it ourselves (it then kills the group,
# QEMU included) and report the interruption.
interrupted=""
vpid=""
# shellcheck disable=SC2317 # called from the traps
on_signal() {
    interrupted="$1"
    if [[ -n "$vpid" ]]; then kill -TERM "$vpid" 2>/dev/null || true; fi
}
trap 'on_signal INT' INT
trap 'on_signal TERM' TERM
trap 'on_signal HUP' HUP
set +e
PATH="$(dirname -- "$vng"):$PATH:/usr/sbin:/sbin" \
    timeout -k 10 "$timeout_s" "$vng" "${vng_args[@]}" </dev/null >"$results/console.log" 2>&1 &
vpid=$!
tpid=""
if [[ "$show_console" -eq 1 ]]; then
    tail -n +1 -F --pid="$vpid" -- "$results/console.log" >&2 2>/dev/null &
    tpid=$!
fi
while :; do
    wait "$vpid"
    vng_rc=$?
    # A trapped signal makes wait return early; wait again until vng is reaped.
    kill -0 "$vpid" 2>/dev/null || break
done
if [[ -n "$tpid" ]]; then wait "$tpid" 2>/dev/null; fi
set -e
trap - INT TERM HUP
if [[ -n "$interrupted" ]]; then
    printf '%s: interrupted (SIG%s); guest stopped; results kept in %s\n' "$prog" "$interrupted" "$results" >&2
    case "$interrupted" in HUP) exit 129 ;; INT) exit 130 ;; *) exit 143 ;; esac
fi
t1="$(date +%s.%N)"

show_tail() {
    printf '%s: last lines of the guest console (%s):\n' "$prog" "$results/console.log" >&2
    tail -n 30 -- "$results/console.log" >&2 || true
}

if [[ -f "$results/rc" ]]; then
    [[ -f "$results/stdout" ]] && cat -- "$results/stdout"
    [[ -f "$results/stderr" ]] && cat -- "$results/stderr" >&2
    rc="$(cat -- "$results/rc")"
    [[ "$rc" =~ ^[0-9]+$ ]] || die "bad exit-code file $results/rc: '$rc'"
    if [[ "$verbose" -eq 1 ]]; then
        # shellcheck source=/dev/null
        . "$results/timing"
        note "$(awk -v a="$t0" -v b="$t1" -v s="${guest_start_uptime:-0}" -v c="${cmd_start_uptime:-0}" -v e="${cmd_end_uptime:-0}" \
            'BEGIN { printf "wall %.1f s; guest uptime at script %.1f s, at CMD %.1f s; CMD ran %.1f s", b - a, s, c, e - c }')"
    fi
    if [[ "$keep" -eq 0 ]]; then rm -rf -- "$results"; fi
    exit "$rc"
fi

if [[ -f "$results/setup-failed" ]]; then
    printf '%s: guest setup failed: %s\n' "$prog" "$(cat -- "$results/setup-failed")" >&2
    cat -- "$results/setup.log" >&2 || true
elif [[ "$vng_rc" -eq 124 || "$vng_rc" -eq 137 ]]; then
    printf '%s: timed out after %s s (guest killed); no exit code from the command\n' "$prog" "$timeout_s" >&2
    [[ -s "$results/stdout" ]] && { printf '%s: partial stdout:\n' "$prog" >&2; tail -n 30 -- "$results/stdout" >&2; }
    [[ -s "$results/stderr" ]] && { printf '%s: partial stderr:\n' "$prog" >&2; tail -n 30 -- "$results/stderr" >&2; }
    show_tail
else
    printf '%s: the guest produced no exit code (vng exit status %s: boot failure?)\n' "$prog" "$vng_rc" >&2
    show_tail
fi
printf '%s: results kept in %s\n' "$prog" "$results" >&2
exit 125
