# Processor-in-the-loop image for QEMU mps2-an386 (Cortex-M4): the controller
# core and generated constants, built with the same compiler and flags as the
# STM32F405 image, plus a semihosting vector runner.
#
#   make -C firmware/ports/qemu-mps2            # build/twmr-pil.elf
#   make -C firmware/ports/qemu-mps2 run IN=vectors.bin OUT=results.bin
#   make ... CORE_DIR=... GEN_DIR=...           # other core/generated folders
# Run by `twmr pil`, which writes the vectors and checks the results.

REPO     := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/../../..)
PORT_DIR := $(REPO)/firmware/ports/qemu-mps2
CORE_DIR ?= $(REPO)/firmware/core
GEN_DIR  ?= $(REPO)/firmware/generated
BUILD    ?= $(PORT_DIR)/build

CROSS ?= arm-none-eabi-
CC    := $(CROSS)gcc
SIZE  := $(CROSS)size
QEMU  ?= qemu-system-arm

include $(REPO)/firmware/ports/stm32f4/arm-flags.mk

CORE_SRCS := $(addprefix $(CORE_DIR)/,$(notdir $(TWMR_CONTROLLER_SRCS))) $(wildcard $(GEN_DIR)/$(TWMR_CFG_SRC))
include $(PORT_DIR)/runtime.mk
PORT_SRCS := $(PORT_DIR)/pil_main.c $(addprefix $(PORT_DIR)/,$(PIL_RUNTIME_SRCS))
INCLUDES  := -I$(CORE_DIR) -I$(GEN_DIR) -I$(PORT_DIR)

ELF  := $(BUILD)/twmr-pil.elf
OBJS := $(addprefix $(BUILD)/obj/,$(notdir $(CORE_SRCS:.c=.o) $(PORT_SRCS:.c=.o)))
vpath %.c $(sort $(dir $(CORE_SRCS) $(PORT_SRCS)))

# Objects depend on the exact compile flags (a changed ARM_OPT or GEN_DIR must
# rebuild everything), recorded in a stamp rewritten only on change.
FLAGS_STAMP := $(BUILD)/flags.txt
FLAGS_TEXT := $(CC) $(ARM_CFLAGS) $(INCLUDES) $(CORE_SRCS)
$(shell mkdir -p $(BUILD); printf '%s\n' '$(FLAGS_TEXT)' | cmp -s - $(FLAGS_STAMP) || printf '%s\n' '$(FLAGS_TEXT)' > $(FLAGS_STAMP))

.PHONY: all run clean check-tools
all: check-tools $(ELF)

check-tools:
	@command -v $(CC) >/dev/null || { echo "error: $(CC) not found: install package gcc-arm-none-eabi (hil/arm/install.sh)" >&2; exit 1; }
	@test -f $(CORE_DIR)/oismc.c || { echo "error: $(CORE_DIR)/oismc.c missing (the controller core)" >&2; exit 1; }

$(BUILD)/obj/%.o: %.c $(FLAGS_STAMP)
	@mkdir -p $(dir $@)
	$(CC) $(ARM_CFLAGS) $(INCLUDES) -MMD -MP -c $< -o $@

$(ELF): $(OBJS) $(PORT_DIR)/mps2_an386.ld
	$(CC) $(ARM_CFLAGS) $(ARM_LDFLAGS) -T $(PORT_DIR)/mps2_an386.ld -Wl,-Map=$(BUILD)/twmr-pil.map $(OBJS) $(ARM_LIBS) -o $@
	@$(SIZE) $@

run: $(ELF)
	$(QEMU) -M mps2-an386 -nographic -monitor none -serial none \
	    -semihosting-config enable=on,target=native -icount shift=0 \
	    -kernel $(ELF) -append "$(IN) $(OUT)"

clean:
	rm -rf $(BUILD)

-include $(OBJS:.o=.d)
