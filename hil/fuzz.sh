#!/usr/bin/env bash
# Fuzz the firmware's frame decoders, E2E check and core with libFuzzer (clang, ASan + UBSan) for a
# bounded time, starting from the committed seed corpus. CI calls:
#
#   bash hil/fuzz.sh --seconds 60
#
# Two targets, built into build/fuzz/:
#   fuzz_core      firmware/fuzz/fuzz_core.c: event programs through fw_on_frame/fw_on_tick of the real
#                  core and controller, with an independent oracle (accepted <=> CRC right, counter exactly
#                  next, values in range; emitted frames valid; torque within its limit); 3/4 of the time
#   fuzz_decoders  the harness cantools writes for the DBC (cantools generate_c_source -f): every
#                  generated unpack/pack round trip on arbitrary bytes (entry: firmware/fuzz/decoders_main.c,
#                  which keeps the empty input from its zero-length VLA); 1/4 of the time
#
# Options: --seconds N (total, default 60), --coverage (llvm-cov line coverage of the core after the run),
#          --keep-corpus (merge what the fuzzer found into the committed corpus: review before committing).
# Exit status: 0 when both ran their time without a finding; 1 on a crash, sanitizer report or oracle
# violation (the input is kept in build/fuzz/artifacts/); 2 on a build or setup failure.
# Needs clang and the libFuzzer runtime: on Debian 12 `apt-get install clang libclang-rt-14-dev llvm`
# (done here when run as root and missing).
set -euo pipefail

here="$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd -- "$here/.." && pwd)"
out="$repo/build/fuzz"
seconds=60
coverage=0
keep=0
while [[ $# -gt 0 ]]; do
    case "$1" in
        --seconds) seconds="$2"; shift 2 ;;
        --seconds=*) seconds="${1#*=}"; shift ;;
        --coverage) coverage=1; shift ;;
        --keep-corpus) keep=1; shift ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) echo "fuzz.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
[[ "$seconds" =~ ^[0-9]+$ && "$seconds" -ge 2 ]] || { echo "fuzz.sh: --seconds wants an integer >= 2" >&2; exit 2; }

fuzzer_rt_ok() { echo 'int LLVMFuzzerTestOneInput(const char *d, long n){(void)d;(void)n;return 0;}' \
    | clang -x c -fsanitize=fuzzer - -o "$out/.probe" >/dev/null 2>&1; }
mkdir -p "$out"
if ! command -v clang >/dev/null || ! fuzzer_rt_ok; then
    if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null; then
        echo "fuzz.sh: installing clang and the libFuzzer runtime (clang libclang-rt-14-dev llvm)" >&2
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -qq clang libclang-rt-14-dev llvm >/dev/null \
            || { apt-get update -qq && apt-get install -y -qq clang libclang-rt-14-dev llvm >/dev/null; }
    fi
    fuzzer_rt_ok || { echo "fuzz.sh: clang with libFuzzer is missing: apt-get install clang libclang-rt-14-dev llvm" >&2; exit 2; }
fi
rm -f "$out/.probe"

core="$repo/firmware/core"
gen="$repo/firmware/generated"
# The one list of sources and flags (firmware/sources.mk, as the Makefiles and twmr.target.build use it).
mkvar() { make -s -C "$repo" -f firmware/sources.mk "print-$1"; }
srcs=()
for f in $(mkvar TWMR_CORE_SRCS) $(mkvar TWMR_GEN_SRCS); do srcs+=("$repo/$f"); done
srcs+=("$gen/$(mkvar TWMR_CFG_SRC)")
# shellcheck disable=SC2054 # the commas belong to -fsanitize=
san=(-g -O1 -fno-omit-frame-pointer -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all)
read -r -a warn <<<"$(mkvar TWMR_WARN)"
python="${PYTHON:-$repo/.venv/bin/python}"
cantools_cli="$(dirname -- "$python")/cantools"

echo "fuzz.sh: building into $out" >&2
clang "${warn[@]}" "${san[@]}" -I"$core" -I"$gen" "$repo/firmware/fuzz/fuzz_core.c" "${srcs[@]}" -o "$out/fuzz_core" \
    || exit 2
# The decoder harness: cantools writes it next to its own copy of the generated C; we compile it against
# the committed firmware/generated/twmr.c (the same DBC, the same pinned cantools version).
rm -rf "$out/cantools" && mkdir -p "$out/cantools"
"$cantools_cli" generate_c_source --no-floating-point-numbers -f -o "$out/cantools" "$repo/firmware/can/twmr.dbc" \
    >/dev/null || exit 2
clang -std=c11 -Wall -Wextra -Wno-format "${san[@]}" -DLLVMFuzzerTestOneInput=cantools_fuzz_one -I"$gen" \
    -c "$out/cantools/twmr_fuzzer.c" -o "$out/cantools/twmr_fuzzer.o" || exit 2
clang "${warn[@]}" "${san[@]}" -I"$gen" "$repo/firmware/fuzz/decoders_main.c" "$out/cantools/twmr_fuzzer.o" \
    "$gen/twmr.c" -o "$out/fuzz_decoders" || exit 2

status=0
summary="$out/summary.json"
echo "{" >"$summary"
run_target() { # name, corpus folder, seconds
    local name="$1" seeds="$2" secs="$3" work="$out/corpus-$1" logf="$out/$1.log" rc
    rm -rf "$work" && mkdir -p "$work" "$out/artifacts" && cp "$seeds"/* "$work"/
    set +e
    "$out/$name" -max_total_time="$secs" -print_final_stats=1 -timeout=10 -rss_limit_mb=2048 \
        -artifact_prefix="$out/artifacts/$name-" "$work" >"$logf" 2>&1
    rc=$?
    set -e
    local execs cov ft corp
    execs="$(sed -n 's/^stat::number_of_executed_units: *//p' "$logf" | tail -n1)"
    cov="$(grep -o 'cov: [0-9]*' "$logf" | tail -n1 | grep -o '[0-9]*' || true)"
    ft="$(grep -o 'ft: [0-9]*' "$logf" | tail -n1 | grep -o '[0-9]*' || true)"
    corp="$(find "$work" -type f | wc -l)"
    printf '  "%s": {"seconds": %s, "exit": %s, "execs": %s, "edges_cov": %s, "features": %s, "corpus": %s},\n' \
        "$name" "$secs" "$rc" "${execs:-0}" "${cov:-0}" "${ft:-0}" "$corp" >>"$summary"
    echo "fuzz.sh: $name: $secs s, ${execs:-0} execs, cov ${cov:-0} edges, ft ${ft:-0}, corpus $corp, exit $rc" >&2
    if [[ "$rc" != 0 ]]; then
        echo "fuzz.sh: $name FOUND A PROBLEM (exit $rc); the log's tail:" >&2
        tail -n 40 "$logf" >&2
        ls -l "$out/artifacts" >&2 || true
        status=1
    fi
    if [[ "$keep" == 1 ]]; then
        "$out/$name" -merge=1 "$seeds" "$work" >/dev/null 2>&1 || true
    fi
}
core_s=$(( seconds * 3 / 4 ))
run_target fuzz_core "$repo/firmware/fuzz/corpus/core" "$core_s"
run_target fuzz_decoders "$repo/firmware/fuzz/corpus/decoders" "$(( seconds - core_s ))"

if [[ "$coverage" == 1 ]]; then
    # Line coverage of the core by the corpus the run ended with (instrumented build, no fuzzing).
    clang "${warn[@]}" -g -O0 -fsanitize=fuzzer -fprofile-instr-generate -fcoverage-mapping -I"$core" -I"$gen" \
        "$repo/firmware/fuzz/fuzz_core.c" "${srcs[@]}" -o "$out/fuzz_core_cov"
    LLVM_PROFILE_FILE="$out/core.profraw" "$out/fuzz_core_cov" -runs=0 "$out/corpus-fuzz_core" >/dev/null 2>&1
    llvm-profdata merge -sparse "$out/core.profraw" -o "$out/core.profdata"
    llvm-cov report "$out/fuzz_core_cov" -instr-profile="$out/core.profdata" "$core/proto.c" "$core/fw.c" \
        "$core/mode.c" "$core/oismc.c" | tee "$out/coverage.txt" >&2
    lines="$(awk '/^TOTAL/ {print $(NF-3)}' "$out/coverage.txt")"
    printf '  "core_line_coverage": "%s",\n' "$lines" >>"$summary"
fi
printf '  "status": %s\n}\n' "$status" >>"$summary"
echo "fuzz.sh: summary in $summary" >&2
exit "$status"
