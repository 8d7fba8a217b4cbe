# rpgrip: one entry point for setting up, building, testing and running.
# Everything built goes under build/; the virtualenv is .venv/.

PYTHON  ?= python3
VENV    := .venv
PY      := $(VENV)/bin/python
BUILD   := build
PORT    ?= /dev/ttyUSB0
# 115200 for the current Nano bootloader (optiboot); 57600 for the "old bootloader".
FLASH_BAUD ?= 115200

DEB_PACKAGES := gcc-avr avr-libc arduino-core-avr arduino-mk avrdude simavr libsimavr-dev libusb-1.0-0

FIRMWARE_ELF := $(BUILD)/firmware/rpgrip_sensor_board.elf
FIRMWARE_HEX := $(BUILD)/firmware/rpgrip_sensor_board.hex
HARNESS      := $(BUILD)/simavr/rpgrip-simavr
NATIVE_TEST  := $(BUILD)/native/test_protocol

CC      ?= cc
CFLAGS_NATIVE := -std=c99 -O2 -Wall -Wextra -Werror -pedantic -g

.PHONY: all deps venv firmware native harness test lint demo bench bench-grasp flash clean

all: firmware native harness

# Debian packages: installed only when a tool or header is missing.
$(BUILD)/.deb-stamp:
	@mkdir -p $(BUILD)
	@missing=""; for p in $(DEB_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
	@touch $@
deps: $(BUILD)/.deb-stamp

$(VENV)/.installed: pyproject.toml
	@[ -x $(PY) ] || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,ray]'
	@touch $@
venv: $(VENV)/.installed

firmware: deps
	$(MAKE) -C firmware BUILD_DIR=$(abspath $(BUILD))/firmware

$(NATIVE_TEST): protocol/c/rpgrip_protocol.c protocol/c/rpgrip_protocol.h protocol/c/test_protocol.c protocol/vectors.txt
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS_NATIVE) -Iprotocol/c -o $@ protocol/c/test_protocol.c protocol/c/rpgrip_protocol.c
native: $(NATIVE_TEST)

$(HARNESS): firmware/simavr/harness.c | deps
	@mkdir -p $(dir $@)
	$(CC) -std=gnu11 -O2 -Wall -Wextra -I/usr/include/simavr -I/usr/include/simavr/parts \
	  -o $@ $< -lsimavr -lsimavrparts -lm -lpthread -lutil
harness: $(HARNESS)

lint: venv
	$(VENV)/bin/ruff check host planner sim protocol tests
	$(VENV)/bin/ruff format --check host planner sim protocol tests
	@# The folders are mapped into rpgrip.*: give mypy that layout through links.
	@mkdir -p $(BUILD)/typecheck/rpgrip
	@for d in host planner sim protocol; do ln -sfn $(CURDIR)/$$d $(BUILD)/typecheck/rpgrip/$$d; done
	cd $(BUILD)/typecheck && $(CURDIR)/$(VENV)/bin/mypy --config-file $(CURDIR)/pyproject.toml \
	  --explicit-package-bases -p rpgrip.host -p rpgrip.protocol -p rpgrip.planner -p rpgrip.sim

test: venv firmware native harness lint
	$(NATIVE_TEST) protocol/vectors.txt
	$(VENV)/bin/pytest -q

demo: venv firmware harness
	$(VENV)/bin/rpgrip demo --firmware

bench: venv firmware harness
	@mkdir -p $(BUILD)/bench
	$(VENV)/bin/rpgrip bench decoder --json $(BUILD)/bench/decoder.json
	$(VENV)/bin/rpgrip bench sensors --firmware --seconds 10 --rate 1000 --json $(BUILD)/bench/sensors.json
	$(VENV)/bin/rpgrip bench servo --json $(BUILD)/bench/servo.json
	$(VENV)/bin/rpgrip bench sim --json $(BUILD)/bench/sim.json
	$(VENV)/bin/rpgrip bench motion --json $(BUILD)/bench/motion.json
	$(VENV)/bin/rpgrip bench planner --json $(BUILD)/bench/planner.json

# The end-to-end experiment (paper Table 2): 20 objects x 3 poses x 2 model sets,
# on the hand-sized `test` set and on `wide` beside it. One work folder keeps the
# calibration, the demonstrations and the hand's ceiling for both (README).
bench-grasp: venv firmware harness
	@mkdir -p $(BUILD)/bench
	$(VENV)/bin/rpgrip bench grasp --objects test --poses 3 --seed 0 --workers 2 \
		--json $(BUILD)/bench/grasp_test.json
	$(VENV)/bin/rpgrip bench grasp --objects wide --poses 3 --seed 0 --workers 2 \
		--json $(BUILD)/bench/grasp_wide.json

flash: firmware
	avrdude -patmega328p -carduino -P$(PORT) -b$(FLASH_BAUD) -D -Uflash:w:$(FIRMWARE_HEX):i

clean:
	rm -rf $(BUILD)
