# The firmware for Linux SocketCAN: build/twmr-fw-linux and its sanitizer twin
# build/twmr-fw-linux-asan (UBSan + ASan), from the portable core, the
# generated C and the Linux port. Works from a fresh clone:
#
#   make -C firmware            # both executables
#   make -C firmware clean
#   make -C firmware BUILD=DIR  # another output folder (default <repo>/build, git-ignored)
#
# Everything under firmware/generated/ is written by `twmr codegen` and committed.

REPO  := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/..)
BUILD ?= $(REPO)/build
CORE  := $(REPO)/firmware/core
GEN   := $(REPO)/firmware/generated
# The controller constants: the committed ones, or a design variant's folder
# written by twmr.codegen (the HIL runner builds e.g. case 4's pole placement so).
CFG   ?= $(GEN)
PORT  := $(REPO)/firmware/ports/linux

# The one list of sources and flags (also read by twmr.fwbuild and hil/fuzz.sh).
include $(REPO)/firmware/sources.mk

CC ?= gcc
WARN  := $(TWMR_WARN)
OPT   ?= -O2 -g
SAN   := -O1 -g $(TWMR_SAN)

# The bus profile of the design (its generated bus_config.h): odrive adds its sources.
PROFILE := $(shell sed -n 's/^\#define BUS_PROFILE BUS_PROFILE_\([A-Z]*\)$$/\1/p' $(CFG)/bus_config.h)
SRCS := $(addprefix $(REPO)/,$(TWMR_CORE_SRCS) $(TWMR_GEN_SRCS)) $(CFG)/$(TWMR_CFG_SRC) $(PORT)/main.c
ifeq ($(PROFILE),ODRIVE)
SRCS += $(addprefix $(REPO)/,$(TWMR_ODRIVE_SRCS)) $(CFG)/$(TWMR_ODRIVE_CFG_SRC)
endif
INCS := -I$(CORE) -I$(CFG) -I$(GEN)

BIN      := $(BUILD)/twmr-fw-linux
BIN_ASAN := $(BUILD)/twmr-fw-linux-asan
OBJ      := $(BUILD)/obj/fw-linux
OBJ_ASAN := $(BUILD)/obj/fw-linux-asan
# Objects mirror the source paths under the repo.
OBJS      := $(patsubst $(REPO)/%.c,$(OBJ)/%.o,$(SRCS))
OBJS_ASAN := $(patsubst $(REPO)/%.c,$(OBJ_ASAN)/%.o,$(SRCS))

.PHONY: all clean check-sources
all: check-sources $(BIN) $(BIN_ASAN)

check-sources:
	@for f in $(SRCS); do test -f "$$f" || { echo "error: $$f missing (firmware/generated/ is written by 'twmr codegen')" >&2; exit 1; }; done

$(OBJ)/%.o: $(REPO)/%.c
	@mkdir -p $(@D)
	$(CC) $(WARN) $(OPT) $(INCS) -MMD -MP -c $< -o $@

$(OBJ_ASAN)/%.o: $(REPO)/%.c
	@mkdir -p $(@D)
	$(CC) $(WARN) $(SAN) $(INCS) -MMD -MP -c $< -o $@

$(BIN): $(OBJS)
	$(CC) $(OPT) $^ -o $@

$(BIN_ASAN): $(OBJS_ASAN)
	$(CC) $(SAN) $^ -o $@

clean:
	rm -rf $(OBJ) $(OBJ_ASAN) $(BIN) $(BIN_ASAN)

-include $(OBJS:.o=.d) $(OBJS_ASAN:.o=.d)
