# The firmware core for in-process campaigns (host/twmr/inproc.py), no port:
#   build/inproc/libtwmr-fw.so          the core + generated C + fw_inproc.c, -O2 (ctypes loads it)
#   build/inproc/twmr-fw-replay-asan    the same core sources in firmware/fuzz/fuzz_core.c's replay
#                                       harness under UBSan + ASan: replays the campaign's wire streams
#
#   make -C firmware/inproc [BUILD=DIR] [CFG=DIR]

REPO  := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/../..)
BUILD ?= $(REPO)/build
CORE  := $(REPO)/firmware/core
GEN   := $(REPO)/firmware/generated
CFG   ?= $(GEN)
OUT   := $(BUILD)/inproc

CC ?= gcc
WARN := -std=c11 -Wall -Wextra -Wconversion -Werror -pedantic
SAN  := -O1 -g -fno-omit-frame-pointer -fsanitize=undefined,address -fno-sanitize-recover=all
CORE_SRCS := $(CORE)/proto.c $(CORE)/mode.c $(CORE)/fw.c $(CORE)/oismc.c $(GEN)/twmr.c $(CFG)/oismc_config.c
INCS := -I$(CORE) -I$(CFG) -I$(GEN)
HDRS := $(wildcard $(CORE)/*.h) $(GEN)/twmr.h $(GEN)/twmr_e2e.h $(CFG)/oismc_config.h $(CFG)/bus_config.h
# The design's bus profile (firmware/sources.mk lists the ODrive profile's extra sources).
include $(REPO)/firmware/sources.mk
PROFILE := $(shell sed -n 's/^\#define BUS_PROFILE BUS_PROFILE_\([A-Z]*\)$$/\1/p' $(CFG)/bus_config.h)
ifeq ($(PROFILE),ODRIVE)
CORE_SRCS += $(addprefix $(REPO)/,$(TWMR_ODRIVE_SRCS)) $(CFG)/$(TWMR_ODRIVE_CFG_SRC)
endif

LIB    := $(OUT)/libtwmr-fw.so
REPLAY := $(OUT)/twmr-fw-replay-asan

.PHONY: all clean
ifeq ($(PROFILE),ODRIVE)
all: $(LIB) # the fuzz replay harness speaks the twmr profile only
else
all: $(LIB) $(REPLAY)
endif

$(LIB): $(CORE_SRCS) $(REPO)/firmware/inproc/fw_inproc.c $(HDRS)
	@mkdir -p $(@D)
	$(CC) $(WARN) -O2 -g -fPIC -shared $(INCS) $(CORE_SRCS) $(REPO)/firmware/inproc/fw_inproc.c -o $@

$(REPLAY): $(CORE_SRCS) $(REPO)/firmware/fuzz/fuzz_core.c $(HDRS)
	@mkdir -p $(@D)
	$(CC) $(WARN) $(SAN) -DFUZZ_REPLAY $(INCS) $(REPO)/firmware/fuzz/fuzz_core.c $(CORE_SRCS) -o $@

clean:
	rm -rf $(OUT)
