#!/bin/sh
# Build the sketch for the Uno and a simavr harness that runs it with UART0 on a pty
# (/tmp/simavr-uart0). Usage: firmware/sim/build.sh [BUILD_DIR] [N_CHANNELS] [uno|mega]
# (defaults /tmp/softarm-fw, the sketch's own 2, and the Uno). Use one BUILD_DIR per build:
# arduino-builder reuses what it finds there. Run the Mega's with `harness ELF atmega2560`.
# Needs: arduino-builder arduino-core-avr (apt), simavr libsimavr-dev, gcc.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-/tmp/softarm-fw}
flags="-DDECIMAL_DIG=17"
if [ -n "${2:-}" ]; then flags="$flags -DN_CHANNELS=$2"; fi
case "${3:-uno}" in
  uno) fqbn=arduino:avr:uno ;;
  mega) fqbn=arduino:avr:mega:cpu=atmega2560 ;;
  *) echo "build.sh: board must be uno or mega, got $3" >&2; exit 2 ;;
esac
mkdir -p "$out/sketch"
arduino-builder -compile -hardware /usr/share/arduino/hardware -hardware /usr/share/arduino-builder \
  -tools /usr/bin -fqbn "$fqbn" -build-path "$out/sketch" -warnings all \
  "-prefs=compiler.cpp.extra_flags=$flags" \
  "$here/../softarm_board/softarm_board.ino" > "$out/sketch.log" 2>&1 || { cat "$out/sketch.log"; exit 1; }
grep -E "^(Sketch uses|Global variables)" "$out/sketch.log"
gcc -O2 -I/usr/include/simavr -o "$out/harness" "$here/harness.c" -lsimavrparts -lsimavr -lpthread -lutil
echo "$out/sketch/softarm_board.ino.elf"
echo "$out/harness"
