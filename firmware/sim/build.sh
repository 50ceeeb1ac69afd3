#!/bin/sh
# Build the sketch for the Uno and a simavr harness that runs it with UART0 on a pty
# (/tmp/simavr-uart0). Usage: firmware/sim/build.sh [BUILD_DIR] [N_CHANNELS]
# (defaults /tmp/softarm-fw and the sketch's own, 2). Use one BUILD_DIR per channel count:
# arduino-builder reuses what it finds there.
# Needs: arduino-builder arduino-core-avr (apt), simavr libsimavr-dev, gcc.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-/tmp/softarm-fw}
flags="-DDECIMAL_DIG=17"
if [ -n "${2:-}" ]; then flags="$flags -DN_CHANNELS=$2"; fi
mkdir -p "$out/sketch"
arduino-builder -compile -hardware /usr/share/arduino/hardware -hardware /usr/share/arduino-builder \
  -tools /usr/bin -fqbn arduino:avr:uno -build-path "$out/sketch" -warnings all \
  "-prefs=compiler.cpp.extra_flags=$flags" \
  "$here/../softarm_board/softarm_board.ino" > "$out/sketch.log" 2>&1 || { cat "$out/sketch.log"; exit 1; }
grep -E "^(Sketch uses|Global variables)" "$out/sketch.log"
gcc -O2 -I/usr/include/simavr -o "$out/harness" "$here/harness.c" -lsimavrparts -lsimavr -lpthread -lutil
echo "$out/sketch/softarm_board.ino.elf"
echo "$out/harness"
