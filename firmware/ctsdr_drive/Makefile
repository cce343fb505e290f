# Offline build with Debian's arduino-mk + arduino-core-avr:
#   make -C firmware/ctsdr_drive            (output in firmware/build-nano/, or OBJDIR=...)
#   make -C firmware/ctsdr_drive upload     (to a Nano on /dev/ttyUSB0; MONITOR_PORT=... for another)
# The Arduino IDE ignores this file: open ctsdr_drive.ino, board "Arduino Nano", upload.
BOARD_TAG    = nano
BOARD_SUB    = atmega328
ARDUINO_DIR  ?= /usr/share/arduino
ARDMK_DIR    ?= /usr/share/arduino
AVR_TOOLS_DIR ?= /usr
ARCHITECTURE = avr
ARDUINO_LIBS =
# outside the sketch folder (the IDE would try to compile it) and git-ignored (firmware/build-*/)
OBJDIR       ?= $(abspath $(CURDIR)/../build-$(BOARD_TAG))
MONITOR_BAUDRATE = 115200
# Debian's avr-libc/gcc pairing lacks DECIMAL_DIG for the core's Print.cpp.
CXXFLAGS     += -DDECIMAL_DIG=9
CFLAGS       += -DDECIMAL_DIG=9
include $(ARDMK_DIR)/Arduino.mk
