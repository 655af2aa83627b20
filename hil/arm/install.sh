#!/usr/bin/env bash
# Install what the real-target side needs: the Arm bare-metal cross compiler
# (gcc-arm-none-eabi + newlib's headers for <stdint.h>), and QEMU's Arm system
# emulator for processor-in-the-loop on mps2-an386 (Cortex-M4).
# With --flash also the proven flashing tools that `twmr flash` wraps
# (openocd, stlink-tools for st-flash, stm32flash).
#
# Idempotent: when everything is present it only checks, in well under 1 s.
# Exit 0 when ready; 1 with a message naming the missing package otherwise.
#
# Usage: hil/arm/install.sh [--flash] [--check]
#   --check   only check; never install (prints the apt-get line to run)
set -euo pipefail

apt_pkgs=(gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm clang-format-14)
check_only=0
for a in "$@"; do
    case "$a" in
        --flash) apt_pkgs+=(openocd stlink-tools stm32flash) ;;
        --check) check_only=1 ;;
        -h|--help) sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) printf 'twmr-arm install: ERROR: unknown option %s (try --help)\n' "$a" >&2; exit 2 ;;
    esac
done

say() { printf 'twmr-arm install: %s\n' "$*"; }
die() { printf 'twmr-arm install: ERROR: %s\n' "$*" >&2; exit 1; }
pkg_installed() {
    [[ "$(dpkg-query -W -f='${db:Status-Status}' "$1" 2>/dev/null || true)" == installed ]]
}

missing=()
if command -v dpkg-query >/dev/null; then
    for p in "${apt_pkgs[@]}"; do
        pkg_installed "$p" || missing+=("$p")
    done
fi

if [[ "${#missing[@]}" -gt 0 ]]; then
    if [[ "$check_only" -eq 1 ]]; then
        die "missing packages: ${missing[*]} -- install with: apt-get install -y ${missing[*]}"
    fi
    [[ "$(id -u)" -eq 0 ]] \
        || die "missing packages: ${missing[*]} -- run as root (sudo $0) or: sudo apt-get install -y ${missing[*]}"
    apt_updated=0
    # Fresh machines (CI images) often ship with empty package lists.
    if ! apt-cache show "${missing[0]}" >/dev/null 2>&1; then
        say "apt-get update"
        apt-get update -qq >/dev/null || die "apt-get update failed"
        apt_updated=1
    fi
    say "apt-get install -y ${missing[*]}"
    if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            "${missing[@]}" >/dev/null 2>&1; then
        if [[ "$apt_updated" -eq 0 ]]; then
            say "apt-get update"
            apt-get update -qq >/dev/null || die "apt-get update failed"
        fi
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            "${missing[@]}" >/dev/null \
            || die "apt-get install failed for: ${missing[*]}"
    fi
    for p in "${missing[@]}"; do
        pkg_installed "$p" || die "package $p is still not installed"
    done
else
    say "apt packages present: ${apt_pkgs[*]}"
fi

# Check the programs themselves (a non-Debian machine has no dpkg to ask).
need_prog() {  # program package
    command -v "$1" >/dev/null || die "$1 not found: install package $2 (apt-get install -y $2)"
}
need_prog arm-none-eabi-gcc gcc-arm-none-eabi
need_prog arm-none-eabi-size binutils-arm-none-eabi
need_prog qemu-system-arm qemu-system-arm
# newlib provides the freestanding-plus headers (stdint.h comes with gcc, but
# string.h/stddef.h users and the nano specs come from newlib).
echo '#include <string.h>' | arm-none-eabi-gcc -x c -fsyntax-only - 2>/dev/null \
    || die "arm-none-eabi-gcc cannot find <string.h>: install package libnewlib-arm-none-eabi"
qemu-system-arm -M help 2>/dev/null | grep -q '^mps2-an386' \
    || die "qemu-system-arm has no machine mps2-an386 (QEMU >= 2.11 needed: package qemu-system-arm)"
say "ready: $(arm-none-eabi-gcc -dumpversion) arm-none-eabi-gcc, $(qemu-system-arm --version | head -n1)"
