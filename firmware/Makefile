# Build the bench firmware for the Arduino Mega 2560 with Debian's gcc-avr and
# arduino-core-avr (no IDE), the host unit tests, and the simavr harness.
#
#   make                 build/bench.elf and build/bench.hex
#   make upload PORT=/dev/ttyACM0
#   make host-test       build and run the host unit tests of the firmware logic
#   make harness         build/bench-sim (simavr harness running build/bench.elf)
#   make sim             build everything and start the harness

ARDUINO ?= /usr/share/arduino/hardware/arduino/avr
CORE := $(ARDUINO)/cores/arduino
VARIANT := $(ARDUINO)/variants/mega
BUILD := build
MCU := atmega2560
F_CPU := 16000000L

CC := avr-gcc
CXX := avr-g++
OBJCOPY := avr-objcopy
AVRSIZE := avr-size

COMMON := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10819 -DARDUINO_AVR_MEGA2560 -DARDUINO_ARCH_AVR \
          -Os -ffunction-sections -fdata-sections -flto -Wall -I$(CORE) -I$(VARIANT) -Isrc \
          -DDECIMAL_DIG=__DECIMAL_DIG__ -DSERIAL_RX_BUFFER_SIZE=256 -DSERIAL_TX_BUFFER_SIZE=256
CFLAGS := $(COMMON) -std=gnu11
CXXFLAGS := $(COMMON) -std=gnu++11 -fno-exceptions -fno-threadsafe-statics
LDFLAGS := -mmcu=$(MCU) -Os -flto -Wl,--gc-sections

APP_SRC := $(wildcard src/*.cpp)
CORE_C := $(wildcard $(CORE)/*.c)
CORE_CXX := $(wildcard $(CORE)/*.cpp)
APP_OBJ := $(patsubst src/%.cpp,$(BUILD)/app/%.o,$(APP_SRC))
CORE_OBJ := $(patsubst $(CORE)/%.c,$(BUILD)/core/%.c.o,$(CORE_C)) \
            $(patsubst $(CORE)/%.cpp,$(BUILD)/core/%.cpp.o,$(CORE_CXX))

.PHONY: all upload host-test harness sim clean

all: $(BUILD)/bench.hex

$(BUILD)/app/%.o: src/%.cpp $(wildcard src/*.h)
	@mkdir -p $(dir $@)
	$(CXX) $(CXXFLAGS) -c $< -o $@

$(BUILD)/core/%.c.o: $(CORE)/%.c
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -c $< -o $@

$(BUILD)/core/%.cpp.o: $(CORE)/%.cpp
	@mkdir -p $(dir $@)
	$(CXX) $(CXXFLAGS) -c $< -o $@

$(BUILD)/core.a: $(CORE_OBJ)
	avr-gcc-ar rcs $@ $^

$(BUILD)/bench.elf: $(APP_OBJ) $(BUILD)/core.a
	$(CC) $(LDFLAGS) -o $@ $(APP_OBJ) $(BUILD)/core.a -lm
	$(AVRSIZE) $@

$(BUILD)/bench.hex: $(BUILD)/bench.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

upload: $(BUILD)/bench.hex
	@test -n "$(PORT)" || (echo "usage: make upload PORT=/dev/ttyACM0" >&2; exit 2)
	avrdude -p $(MCU) -c wiring -P $(PORT) -b 115200 -D -U flash:w:$<:i

HOST_SRC := src/protocol.cpp src/planner.cpp src/safety.cpp src/settings.cpp
$(BUILD)/host-test: test/test_logic.cpp $(HOST_SRC) $(wildcard src/*.h)
	@mkdir -p $(BUILD)
	g++ -std=c++11 -O1 -g -Wall -Wextra -fsanitize=address,undefined -fno-sanitize-recover=all \
	    -Isrc -o $@ test/test_logic.cpp $(HOST_SRC)

host-test: $(BUILD)/host-test
	./$(BUILD)/host-test

SIMAVR_CFLAGS = $(shell pkg-config --cflags simavr)

$(BUILD)/bench-sim: sim/bench_sim.c
	@mkdir -p $(BUILD)
	gcc -O2 -Wall -o $@ $< $(SIMAVR_CFLAGS) -lsimavr -lelf -lpthread -lutil -lm

harness: $(BUILD)/bench-sim $(BUILD)/bench.hex

sim: harness
	./$(BUILD)/bench-sim --elf $(BUILD)/bench.elf

clean:
	rm -rf $(BUILD)
