# STM32F405 firmware image: the portable core (firmware/core), the generated
# constants and frame code (firmware/generated), and this port's start-up,
# clock, bxCAN, timer and watchdog code. Independent of firmware/Makefile
# (which builds the Linux port with the host gcc); both compile the same
# core and generated sources.
#
#   make -C firmware/ports/stm32f4          # ELF + .bin + .hex, size report, budget check
#   make -C firmware/ports/stm32f4 size     # the report only (--json: make size-json)
#   make ... CAN_BITRATE=500000             # bit rate (board.h; the DBC says 1 Mbit/s)
#   make ... HSE_HZ=25000000                # another crystal
#   make ... DESIGN=design/odrive.toml      # another design (here: the ODrive bus profile), into build/odrive/
#   make ... CFG_DIR=DIR                    # a design folder `twmr codegen --design F --out DIR` wrote
# Flash with: twmr flash firmware/ports/stm32f4/build/twmr-stm32f405.elf
#
# The bus profile is the design's: BUS_PROFILE of its generated bus_config.h.
# twmr (default) compiles the core and the twmr.dbc codec; odrive adds
# TWMR_ODRIVE_SRCS (estimator, CANSimple and IMU Sample codecs) and the
# design's estimator constants (firmware/sources.mk).

SHELL := /bin/bash
REPO     := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/../../..)
PORT_DIR := $(REPO)/firmware/ports/stm32f4
CORE_DIR ?= $(REPO)/firmware/core
GEN_DIR  ?= $(REPO)/firmware/generated
TWMR     ?= $(REPO)/.venv/bin/twmr
# The design's constants (controller, bus config, estimator): the committed ones,
# or DESIGN's, generated into its build folder (codegen rewrites only changed files).
ifdef DESIGN
BUILD    ?= $(PORT_DIR)/build/$(basename $(notdir $(DESIGN)))
CFG_DIR  ?= $(BUILD)/config
DESIGN_FILE := $(if $(filter /%,$(DESIGN)),$(DESIGN),$(REPO)/$(DESIGN))
CODEGEN_MSG := $(shell cd $(REPO) && $(TWMR) codegen --design $(DESIGN_FILE) --out $(CFG_DIR) 2>&1 >/dev/null; echo "rc=$$?")
ifeq ($(filter rc=0,$(CODEGEN_MSG)),)
$(error DESIGN=$(DESIGN) (a path from the repository root): $(filter-out rc=%,$(CODEGEN_MSG)))
endif
endif
BUILD    ?= $(PORT_DIR)/build
CFG_DIR  ?= $(GEN_DIR)

CROSS   ?= arm-none-eabi-
CC      := $(CROSS)gcc
OBJCOPY := $(CROSS)objcopy
PYTHON  ?= python3

include $(PORT_DIR)/arm-flags.mk

PROFILE   := $(shell sed -n 's/^\#define BUS_PROFILE BUS_PROFILE_\([A-Z]*\)$$/\1/p' $(CFG_DIR)/bus_config.h 2>/dev/null)
CORE_SRCS := $(TWMR_CORE_SRCS)
GEN_SRCS  := $(TWMR_GEN_SRCS)
CFG_SRCS  := $(CFG_DIR)/$(TWMR_CFG_SRC)
ifeq ($(PROFILE),ODRIVE)
# Until the ODrive core lands whole, a profile source not in the tree yet is left out with a warning.
ODRIVE_MISSING := $(filter-out $(patsubst $(REPO)/%,%,$(wildcard $(addprefix $(REPO)/,$(TWMR_ODRIVE_SRCS)))),$(TWMR_ODRIVE_SRCS))
$(if $(ODRIVE_MISSING),$(warning ODrive profile: $(ODRIVE_MISSING) not in the tree yet, left out))
ODRIVE_SRCS := $(filter-out $(ODRIVE_MISSING),$(TWMR_ODRIVE_SRCS))
CORE_SRCS += $(filter firmware/core/%,$(ODRIVE_SRCS))
GEN_SRCS  += $(filter firmware/generated/%,$(ODRIVE_SRCS))
CFG_SRCS  += $(CFG_DIR)/$(TWMR_ODRIVE_CFG_SRC)
# The profile's own objects, reported apart by size_report.py (what the profile adds to the image).
PROFILE_OBJS := $(addprefix $(BUILD)/obj/,$(notdir $(ODRIVE_SRCS:.c=.o))) $(BUILD)/obj/cfg_$(TWMR_ODRIVE_CFG_SRC:.c=.o)
endif
CORE_SRCS := $(sort $(addprefix $(CORE_DIR)/,$(notdir $(CORE_SRCS))))
GEN_SRCS  := $(sort $(addprefix $(GEN_DIR)/,$(notdir $(GEN_SRCS))))
PORT_SRCS := $(addprefix $(PORT_DIR)/,startup.c clock.c bxcan.c timebase.c main.c build_id.c)
SRCS      := $(CORE_SRCS) $(GEN_SRCS) $(CFG_SRCS) $(PORT_SRCS)
INCLUDES  := -I$(CORE_DIR) -I$(CFG_DIR) -I$(GEN_DIR) -I$(PORT_DIR) -I$(BUILD)
# The design's sources compile by an explicit rule (cfg_*.o): GEN_DIR also holds the committed ones.
vpath %.c $(sort $(dir $(CORE_SRCS) $(GEN_SRCS) $(PORT_SRCS)))

NAME := twmr-stm32f405
ELF  := $(BUILD)/$(NAME).elf
OBJS := $(addprefix $(BUILD)/obj/,$(notdir $(CORE_SRCS:.c=.o) $(GEN_SRCS:.c=.o) $(PORT_SRCS:.c=.o))) \
        $(addprefix $(BUILD)/obj/cfg_,$(notdir $(CFG_SRCS:.c=.o)))

# ---- What the image embeds ------------------------------------------------
# The design hash (OISMC_DESIGN_SHA256) and Ts (OISMC_TS_US) come from the
# generated controller header, included by build_id.c and board.h.
CONFIG_H := $(CFG_DIR)/oismc_config.h
# Content hash, git-independent: sha256 over every file that goes into the
# image, sorted by repo-relative path, each as "path\0" + its bytes.
# twmr.flash.content_hash() recomputes it the same way.
HASHED := $(sort $(patsubst $(REPO)/%,%,$(SRCS) $(wildcard $(CORE_DIR)/*.h $(GEN_DIR)/*.h $(CFG_DIR)/*.h $(PORT_DIR)/*.h) \
            $(PORT_DIR)/stm32f405.ld $(PORT_DIR)/arm-flags.mk $(PORT_DIR)/Makefile))
CONTENT_HASH := $(shell cd $(REPO) && for f in $(HASHED); do printf '%s\0' "$$f"; cat "$$f"; done | sha256sum | cut -c1-64)

BUILD_DEFS :=
ifdef CAN_BITRATE
BUILD_DEFS += -DBOARD_CAN_BITRATE=$(CAN_BITRATE)u
endif
ifdef HSE_HZ
BUILD_DEFS += -DBOARD_HSE_HZ=$(HSE_HZ)u
endif

# The content hash goes through a header rewritten only when it changes, so
# a rebuild recompiles only build_id.o.
ID_H := $(BUILD)/build_id_values.h
ID_TEXT := \#define TWMR_CONTENT_HASH "$(CONTENT_HASH)"
$(shell mkdir -p $(BUILD); printf '%s\n' '$(ID_TEXT)' > $(ID_H).new; cmp -s $(ID_H).new $(ID_H) || mv $(ID_H).new $(ID_H); rm -f $(ID_H).new)

# Objects depend on the exact compile flags (a changed ARM_OPT, CAN_BITRATE or
# flag file must rebuild everything), recorded in a stamp rewritten only on change.
FLAGS_STAMP := $(BUILD)/flags.txt
FLAGS_TEXT := $(CC) $(ARM_CFLAGS) $(BUILD_DEFS) $(INCLUDES)
$(shell mkdir -p $(BUILD); printf '%s\n' '$(FLAGS_TEXT)' | cmp -s - $(FLAGS_STAMP) || printf '%s\n' '$(FLAGS_TEXT)' > $(FLAGS_STAMP))

.PHONY: all size size-json clean check-inputs
all: check-inputs $(ELF) $(BUILD)/$(NAME).bin $(BUILD)/$(NAME).hex size

check-inputs:
	@command -v $(CC) >/dev/null || { echo "error: $(CC) not found: install package gcc-arm-none-eabi (hil/arm/install.sh)" >&2; exit 1; }
	@test -n "$(CORE_SRCS)" || { echo "error: no sources in $(CORE_DIR)" >&2; exit 1; }
	@test -f "$(CONFIG_H)" || { echo "error: $(CONFIG_H) missing: run 'twmr codegen'" >&2; exit 1; }
	@test -n "$(PROFILE)" || { echo "error: no BUS_PROFILE in $(CFG_DIR)/bus_config.h: run 'twmr codegen'" >&2; exit 1; }

$(BUILD)/obj/%.o: %.c $(FLAGS_STAMP)
	@mkdir -p $(dir $@)
	$(CC) $(ARM_CFLAGS) $(BUILD_DEFS) $(INCLUDES) -MMD -MP -c $< -o $@

$(BUILD)/obj/cfg_%.o: $(CFG_DIR)/%.c $(FLAGS_STAMP)
	@mkdir -p $(dir $@)
	$(CC) $(ARM_CFLAGS) $(BUILD_DEFS) $(INCLUDES) -MMD -MP -c $< -o $@

$(BUILD)/obj/build_id.o: $(ID_H)
$(BUILD)/obj/build_id.o: ARM_CFLAGS += -include $(ID_H)

$(ELF): $(OBJS) $(PORT_DIR)/stm32f405.ld
	$(CC) $(ARM_LDFLAGS) -T $(PORT_DIR)/stm32f405.ld -Wl,-Map=$(BUILD)/$(NAME).map $(OBJS) $(ARM_LIBS) -o $@

$(BUILD)/$(NAME).bin: $(ELF)
	$(OBJCOPY) -O binary $< $@
$(BUILD)/$(NAME).hex: $(ELF)
	$(OBJCOPY) -O ihex $< $@

# The controller alone, for the budget (see size_report.py).
CTL_OBJS := $(BUILD)/obj/controller_only.o $(BUILD)/obj/oismc.o $(BUILD)/obj/cfg_oismc_config.o
$(BUILD)/controller_only.elf: $(CTL_OBJS)
	$(CC) $(ARM_LDFLAGS) -Wl,-e,controller_only_entry -Wl,--gc-sections $(CTL_OBJS) $(ARM_LIBS) -o $@
$(BUILD)/obj/controller_only.o: $(PORT_DIR)/controller_only.c
$(BUILD)/obj/size_probe.o: $(PORT_DIR)/size_probe.c

size: $(ELF) $(BUILD)/controller_only.elf $(BUILD)/obj/size_probe.o
	@$(PYTHON) $(PORT_DIR)/size_report.py --cross $(CROSS) --image $(ELF) \
	    --controller $(BUILD)/controller_only.elf --probe $(BUILD)/obj/size_probe.o \
	    --objects $(BUILD)/obj/oismc.o $(BUILD)/obj/cfg_oismc_config.o \
	    --profile $(PROFILE) $(if $(PROFILE_OBJS),--profile-objects $(PROFILE_OBJS))
size-json: $(ELF) $(BUILD)/controller_only.elf $(BUILD)/obj/size_probe.o
	@$(PYTHON) $(PORT_DIR)/size_report.py --cross $(CROSS) --image $(ELF) \
	    --controller $(BUILD)/controller_only.elf --probe $(BUILD)/obj/size_probe.o \
	    --objects $(BUILD)/obj/oismc.o $(BUILD)/obj/cfg_oismc_config.o \
	    --profile $(PROFILE) $(if $(PROFILE_OBJS),--profile-objects $(PROFILE_OBJS)) --json

clean:
	rm -rf $(BUILD)

-include $(wildcard $(BUILD)/obj/*.d)
