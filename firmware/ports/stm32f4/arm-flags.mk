# Compiler and linker flags shared by every Cortex-M4 image (the STM32F405
# firmware and the QEMU PIL image), so the instruction counts measured under
# QEMU are those of the code that runs on the robot.
#
# Soft-float ABI: the controller is integer-only, and soft-float keeps any
# accidental float use visible (it would pull __aeabi_f* helpers into the
# size report) instead of silently using the FPU.
ARM_ARCH    := -mcpu=cortex-m4 -mthumb -mfloat-abi=soft
ARM_OPT     ?= -Os
include $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/../../sources.mk)
ARM_WARN    := $(TWMR_WARN) -Wshadow -Wstrict-prototypes
ARM_CFLAGS  := $(ARM_ARCH) $(ARM_OPT) -g $(ARM_WARN) -ffreestanding -ffunction-sections -fdata-sections -fno-common
# newlib-nano supplies memcpy/memset (GCC emits calls to them even in
# freestanding code); libgcc the 64-bit division helpers. No syscalls are
# referenced, so no system stubs are linked.
ARM_LDFLAGS := $(ARM_ARCH) -nostartfiles --specs=nano.specs -Wl,--gc-sections -Wl,--no-warn-rwx-segments
ARM_LIBS    := -Wl,--start-group -lc -lgcc -Wl,--end-group
