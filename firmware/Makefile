# colonypick arm firmware (ATmega328P / Arduino Uno, plain avr-libc) and its simavr harness.
#
#   make            firmware: build/colonypick_arm.elf and .hex, prints flash and RAM use
#   make sim        the simavr harness: build/armsim, and build/colonypick_arm_test.elf (the
#                   firmware with test-only commands, for the simulator only: never flash it)
#   make flash PORT=/dev/ttyACM0   upload with avrdude (Uno bootloader, 115200 baud)
#   make clean
#
# Debian packages: gcc-avr avr-libc (firmware), libsimavr-dev (harness), avrdude (flash).

MCU     ?= atmega328p
F_CPU   ?= 16000000UL
BUILD   ?= build
PORT    ?= /dev/ttyACM0

CC      = avr-gcc
OBJCOPY = avr-objcopy
SIZE    = avr-size
CFLAGS  = -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror \
          -ffunction-sections -fdata-sections -fshort-enums
LDFLAGS = -mmcu=$(MCU) -Wl,--gc-sections

SRC = src/main.c
HDR = src/channels.h

HOSTCC      ?= cc
SIM_CFLAGS  ?= -O2 -Wall -Wextra -std=gnu11 -I/usr/include/simavr
SIM_LDLIBS  ?= -lsimavr -lutil

.PHONY: all sim size flash clean

all: $(BUILD)/colonypick_arm.hex size

$(BUILD):
	mkdir -p $(BUILD)

$(BUILD)/colonypick_arm.elf: $(SRC) $(HDR) Makefile | $(BUILD)
	$(CC) $(CFLAGS) $(LDFLAGS) -o $@ $(SRC) -lm

$(BUILD)/colonypick_arm.hex: $(BUILD)/colonypick_arm.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(BUILD)/colonypick_arm.elf
	@$(SIZE) -A $< | awk '/^\.text|^\.data/ {flash += $$2} /^\.data|^\.bss|^\.noinit/ {ram += $$2} \
	  END {printf "flash %d bytes (%.1f%% of 32256)\nram %d bytes (%.1f%% of 2048)\n", \
	  flash, 100*flash/32256, ram, 100*ram/2048}'

sim: $(BUILD)/armsim $(BUILD)/colonypick_arm_test.elf

# the simulator's test build: the same firmware plus test-only commands (Z: hang the main loop)
$(BUILD)/colonypick_arm_test.elf: $(SRC) $(HDR) Makefile | $(BUILD)
	$(CC) $(CFLAGS) -DCOLONYPICK_TEST_HOOKS $(LDFLAGS) -o $@ $(SRC) -lm

$(BUILD)/armsim: sim/armsim.c Makefile | $(BUILD)
	$(HOSTCC) $(SIM_CFLAGS) -o $@ sim/armsim.c $(SIM_LDLIBS)

flash: $(BUILD)/colonypick_arm.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
