# Build the ATmega328P firmware with the Debian AVR toolchain and the Arduino core in
# /usr/share/arduino (no IDE, nothing downloaded), plus two host programs:
#   build/proto_host  the firmware's protocol code driven from stdin (tests)
#   build/harness     the simavr firmware-in-the-loop harness
# Usage: make [all|firmware|host|harness|size|clean] [PRESSURE=analog|ms5837]
#        [SENSOR_PERIOD_MS=20] [SOUND_SPEED_MPS=1480] [BUILD=build]

ARDUINO ?= /usr/share/arduino/hardware/arduino/avr
CORE := $(ARDUINO)/cores/arduino
VARIANT := $(ARDUINO)/variants/standard
WIRE := $(ARDUINO)/libraries/Wire/src

BUILD ?= build
PRESSURE ?= analog
SENSOR_PERIOD_MS ?= 20
SOUND_SPEED_MPS ?= 1480
SONAR_MAX_MM ?= 5000
HOST_TIMEOUT_MS ?= 300

MCU := atmega328p
F_CPU := 16000000L
CC := avr-gcc
CXX := avr-g++
AR := avr-gcc-ar
OBJCOPY := avr-objcopy
SIZE := avr-size

ifeq ($(PRESSURE),analog)
PRESSURE_DEF := -DPRESSURE_ANALOG=1
else ifeq ($(PRESSURE),ms5837)
PRESSURE_DEF := -DPRESSURE_MS5837=1
else
$(error PRESSURE must be analog or ms5837, not '$(PRESSURE)')
endif

# Arduino platform flags (1.8.7 core); DECIMAL_DIG: Debian's core vs gcc-avr 5.4 fix.
# The serial buffers are raised to 128 bytes for the core and the sketch alike.
DEFS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR \
        -DSERIAL_RX_BUFFER_SIZE=128 -DSERIAL_TX_BUFFER_SIZE=128
INCS := -I$(CORE) -I$(VARIANT) -I$(WIRE) -I$(WIRE)/utility -Isrc
COMMON := $(DEFS) $(INCS) -Os -g -flto -ffunction-sections -fdata-sections -Wall
CFLAGS := $(COMMON) -std=gnu11 -fno-fat-lto-objects
CXXFLAGS := $(COMMON) -std=gnu++11 -fno-exceptions -fno-threadsafe-statics -fpermissive \
            -fno-devirtualize -fno-use-cxa-atexit -DDECIMAL_DIG=__DECIMAL_DIG__
OPTIONS := -DSENSOR_PERIOD_MS=$(SENSOR_PERIOD_MS) -DSOUND_SPEED_MPS=$(SOUND_SPEED_MPS) \
           -DSONAR_MAX_MM=$(SONAR_MAX_MM) -DHOST_TIMEOUT_MS=$(HOST_TIMEOUT_MS) $(PRESSURE_DEF)
LDFLAGS := -mmcu=$(MCU) -Os -flto -fuse-linker-plugin -Wl,--gc-sections

CORE_C := $(wildcard $(CORE)/*.c)
CORE_CPP := $(wildcard $(CORE)/*.cpp)
CORE_S := $(wildcard $(CORE)/*.S)
CORE_OBJ := $(patsubst $(CORE)/%,$(BUILD)/core/%.o,$(CORE_C) $(CORE_CPP) $(CORE_S))
WIRE_OBJ := $(BUILD)/wire/Wire.cpp.o $(BUILD)/wire/twi.c.o

ELF := $(BUILD)/auv_slave.elf
HEX := $(BUILD)/auv_slave.hex

.PHONY: all firmware host harness size clean
all: firmware host harness
firmware: $(HEX) size
host: $(BUILD)/proto_host
harness: $(BUILD)/harness

# Rebuild the sketch when the build options change.
$(BUILD)/options.txt: FORCE
	@mkdir -p $(@D)
	@echo '$(OPTIONS)' | cmp -s - $@ || echo '$(OPTIONS)' > $@
FORCE:

$(BUILD)/core/%.c.o: $(CORE)/%.c
	@mkdir -p $(@D)
	$(CC) $(CFLAGS) -c $< -o $@
$(BUILD)/core/%.cpp.o: $(CORE)/%.cpp
	@mkdir -p $(@D)
	$(CXX) $(CXXFLAGS) -c $< -o $@
$(BUILD)/core/%.S.o: $(CORE)/%.S
	@mkdir -p $(@D)
	$(CC) $(DEFS) $(INCS) -x assembler-with-cpp -flto -c $< -o $@
$(BUILD)/core.a: $(CORE_OBJ)
	rm -f $@
	$(AR) rcs $@ $^

$(BUILD)/wire/Wire.cpp.o: $(WIRE)/Wire.cpp
	@mkdir -p $(@D)
	$(CXX) $(CXXFLAGS) -c $< -o $@
$(BUILD)/wire/twi.c.o: $(WIRE)/utility/twi.c
	@mkdir -p $(@D)
	$(CC) $(CFLAGS) -c $< -o $@

$(BUILD)/protocol.avr.o: src/protocol.c src/protocol.h
	@mkdir -p $(@D)
	$(CC) $(CFLAGS) -std=c99 -Wextra -Werror -c $< -o $@
$(BUILD)/auv_slave.o: auv_slave/auv_slave.ino src/protocol.h $(BUILD)/options.txt
	@mkdir -p $(@D)
	$(CXX) $(CXXFLAGS) $(OPTIONS) -Wextra -x c++ -include Arduino.h -c $< -o $@

$(ELF): $(BUILD)/auv_slave.o $(BUILD)/protocol.avr.o $(WIRE_OBJ) $(BUILD)/core.a
	$(CC) $(LDFLAGS) $^ -lm -o $@
$(HEX): $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@
size: $(ELF)
	$(SIZE) --format=avr --mcu=$(MCU) $(ELF)

# ---- host programs ------------------------------------------------------------------
HOST_CC ?= gcc
HOST_CFLAGS := -std=c99 -O2 -Wall -Wextra -Werror -Isrc
SIMAVR_INC := -I/usr/include/simavr -I/usr/include/simavr/parts
SIMAVR_LIBS := -lsimavrparts -lsimavr -lpthread -lutil

$(BUILD)/proto_host: host/proto_host.c src/protocol.c src/protocol.h
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) host/proto_host.c src/protocol.c -o $@
$(BUILD)/harness: sim/harness.c
	@mkdir -p $(@D)
	$(HOST_CC) -std=gnu99 -O2 -Wall -Wextra $(SIMAVR_INC) $< -o $@ $(SIMAVR_LIBS) -lm

clean:
	rm -rf $(BUILD)
