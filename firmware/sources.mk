# The firmware's one list of sources and flags. Included by firmware/Makefile and the ports' Makefiles,
# read by twmr.fwbuild (twmr verify, the tests) and by hil/fuzz.sh (make -s -f firmware/sources.mk print-NAME).
# Paths are relative to the repository root; the design's constants folder (default firmware/generated)
# holds oismc_config.c.

# The portable core: frame checks, mode machine, glue, controller.
TWMR_CORE_SRCS := firmware/core/proto.c firmware/core/mode.c firmware/core/fw.c firmware/core/oismc.c
# The controller alone (the verify harness, PIL, the size probe).
TWMR_CONTROLLER_SRCS := firmware/core/oismc.c
# Generated from the DBC by twmr codegen (committed).
TWMR_GEN_SRCS := firmware/generated/twmr.c
# Generated from the design by twmr codegen, in the design's folder.
TWMR_CFG_SRC := oismc_config.c
# The ODrive bus profile's sources on top of the core (a design whose bus_config.h says
# BUS_PROFILE_ODRIVE): the estimator and the IMU Sample / CANSimple codecs, plus the
# design folder's estimator constants.
TWMR_ODRIVE_SRCS := firmware/core/estimator.c firmware/generated/imu.c firmware/generated/odrive.c
TWMR_ODRIVE_CFG_SRC := estimator_config.c
TWMR_INC_DIRS := firmware/core firmware/generated
# Warnings every build of the core uses (host gcc/clang and arm-none-eabi-gcc alike).
TWMR_WARN := -std=c11 -Wall -Wextra -Wconversion -Werror -pedantic
# The sanitizer builds (twmr-fw-linux-asan, the verify harness with --sanitize, the tests).
TWMR_SAN := -fsanitize=undefined,address -fno-sanitize-recover=undefined -fno-omit-frame-pointer

print-%:
	@echo $($*)
