# The two entry points of the README: `make hil` (set up, build, run the default HIL
# scenario over vcan) and `make test` (set up, build, run every test suite).
# Everything else here is a step of those two.

SHELL := /bin/bash
.SHELLFLAGS := -euo pipefail -c
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
TWMR := $(VENV)/bin/twmr
SCENARIO ?= case3-matched
OUT ?= out
GUEST_OUT := build/guest

.PHONY: setup setup-system setup-python firmware hil test lint test-host test-guest verify pil compare thesis fuzz faults inproc codegen-check format-check mutate mutate-sample

## setup: system packages (QEMU + guest kernel for vcan, ARM toolchain) and the Python venv
setup: setup-python setup-system

setup-system: setup-python
	PYTHON=$(PY) bash hil/vm/install.sh
	bash hil/arm/install.sh

setup-python: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

firmware: setup-python build/canserver build/canserver-asan
	$(MAKE) -C firmware
	$(MAKE) -C firmware/ports/stm32f4
	$(TWMR) hil case4-place --build-only   # the pole-placement variant case 4 runs
	$(TWMR) hil case3-matched --design design/odrive.toml --build-only   # the ODrive bus profile (issue 12)

## build/canserver: vcan0 of the guest served to a loop on the host (socketcand's raw mode; twmr.hil.remote)
CANSERVER_CFLAGS := -std=c11 -O2 -Wall -Wextra -Wconversion -Werror
build/canserver: hil/vm/canserver.c
	mkdir -p build
	$(CC) $(CANSERVER_CFLAGS) -o $@ $<
# The vcan suite runs this one (tests/test_canserver_vcan.py): a memory error or UB on a hostile command fails it.
build/canserver-asan: hil/vm/canserver.c
	mkdir -p build
	$(CC) $(CANSERVER_CFLAGS) -g -fsanitize=address,undefined -fno-sanitize-recover=all -o $@ $<

## hil: the main job — a lockstep HIL run of $(SCENARIO) over vcan (inside the guest kernel when needed)
hil: setup firmware
	mkdir -p $(OUT)
	$(TWMR) hil $(SCENARIO) --plot $(OUT)/hil-$(SCENARIO).png --log $(OUT)/hil-$(SCENARIO).log --csv $(OUT)/hil-$(SCENARIO).csv \
	  --record $(OUT)/hil-$(SCENARIO).mcap

## test: every suite; CI runs exactly this
test: setup firmware lint codegen-check test-host mutate-sample verify pil compare thesis fuzz faults inproc test-guest

lint: format-check
	$(VENV)/bin/ruff check host tests bench
	$(VENV)/bin/mypy

## format-check: the firmware's one C style (.clang-format)
C_FORMATTED := firmware/core/fw.c firmware/core/fw.h firmware/core/mode.c firmware/core/mode.h \
	firmware/core/oismc.c firmware/core/oismc.h firmware/core/proto.c firmware/core/proto.h \
	firmware/core/estimator.c firmware/core/estimator.h \
	firmware/ports/linux/main.c hil/vm/canserver.c
format-check:
	clang-format-14 --dry-run --Werror $(C_FORMATTED)

codegen-check:
	$(TWMR) codegen --check

test-host:
	TWMR_REQUIRE_MARKERS=arm,vm,fuzz,dask $(VENV)/bin/pytest -m "not vcan" -q

verify:
	$(TWMR) verify --vectors 1000000

pil:
	$(TWMR) pil --max-instructions 800

# Thesis chapter 5 regenerated (every figure and table with a status, the three-claim verdict), a CI artifact.
thesis:
	mkdir -p artifacts && $(TWMR) thesis --quick --out artifacts/thesis

# libFuzzer (clang, ASan + UBSan) on the frame decoders, the E2E check and the core: 60 s, no finding allowed.
fuzz:
	bash hil/fuzz.sh --seconds 60

# The reduced fault campaign over vcan (inside the guest kernel): 0 false accepts, 0 crashes, 0 torque excursions.
# The quick matrix (in the vcan guest), then the odrive bus profile's, in-process (~10 s; docs/faults.md).
faults:
	mkdir -p artifacts && $(TWMR) faults --quick --markdown artifacts/faults.md
	$(TWMR) faults --quick --design design/odrive.toml --target inproc --markdown artifacts/faults-odrive.md

# The high-volume fault campaign on the firmware core in-process (a shared library, the same injector and
# model as `faults`, plus a UBSan + ASan replay of every wire stream): >= 10^5 faults, 0 false accepts.
inproc: setup-python
	$(MAKE) -C firmware/inproc
	mkdir -p artifacts && $(PY) -m twmr.target.inproc --faults 100000 --interface wire | tee artifacts/inproc.md

# The comparison report for a small sweep, kept as a CI artifact (git-ignored).
compare:
	$(TWMR) compare --quick --jobs 2 --vm never --out artifacts/compare   # the HIL variant: make hil / test-guest

# The vcan suite (files tests/test_*vcan*.py, marker vcan) runs inside the guest kernel
# (the host kernel has no CAN); a skipped or empty vcan suite fails.
# Exit status 125 means the guest itself failed (boot, emulator glitch), not the tests: one retry.
GUEST_PYTEST = bash hil/vm/run-in-guest.sh --rwdir $(GUEST_OUT) --timeout 1500 -- \
	  env TWMR_REQUIRE_MARKERS=vcan $(VENV)/bin/pytest -m vcan -q -p no:cacheprovider $(wildcard tests/test_*vcan*.py)
# Firmware of the vcan suite's own designs, built here: gcc under TCG takes minutes.
GUEST_DESIGNS := $(wildcard tests/designs/*.toml)
test-guest:
	rm -rf $(GUEST_OUT) && mkdir -p $(GUEST_OUT)
	$(PY) -c 'import sys; from twmr.control.designfile import load_design; from twmr.hil.loop import firmware_for; [firmware_for(load_design(p)) for p in sys.argv[1:]]' $(GUEST_DESIGNS)
	$(GUEST_PYTEST) || { rc=$$?; if [ $$rc -eq 125 ]; then echo "guest failed to run (125): retrying once"; $(GUEST_PYTEST); else exit $$rc; fi; }

## mutate: the full mutation run of the core (mutmut over the Python core modules, universalmutator over
## firmware/core), a module at a time, one mutant at a time (MUTATE_JOBS=N for more); writes the score per
## module to docs/testing.md and the verdicts to docs/mutation/MODULE.json. Long: hours on a shared 2-core machine.
mutate: setup-python
	$(PY) tools/mutate.py run

# The seeded sample of the mutants (CI, a few minutes): each must still be killed or be on the documented
# equivalent list of docs/testing.md.
mutate-sample: setup-python
	$(PY) tools/mutate.py sample
