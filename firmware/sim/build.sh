#!/bin/sh
# Build the sketch for the Uno and a simavr harness that runs it with UART0 on a pty
# (/tmp/simavr-uart0). Usage: firmware/sim/build.sh [BUILD_DIR]   (default /tmp/softarm-fw)
# Needs: arduino-builder arduino-core-avr (apt), simavr libsimavr-dev, gcc.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-/tmp/softarm-fw}
mkdir -p "$out/sketch"
arduino-builder -compile -hardware /usr/share/arduino/hardware -hardware /usr/share/arduino-builder \
  -tools /usr/bin -fqbn arduino:avr:uno -build-path "$out/sketch" -warnings all \
  -prefs=compiler.cpp.extra_flags=-DDECIMAL_DIG=17 \
  "$here/../softarm_board/softarm_board.ino" > "$out/sketch.log" 2>&1 || { cat "$out/sketch.log"; exit 1; }
grep -E "^(Sketch uses|Global variables)" "$out/sketch.log"
gcc -O2 -I/usr/include/simavr -o "$out/harness" "$here/harness.c" -lsimavrparts -lsimavr -lpthread -lutil
echo "$out/sketch/softarm_board.ino.elf"
echo "$out/harness"
