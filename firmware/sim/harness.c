// Run the compiled sketch under simavr (an ATmega328P, the Uno, or with a second argument
// atmega2560, the Mega; 16 MHz) with UART0 on a pty, the symlink /tmp/simavr-uart0;
// tests/test_board_firmware.py drives it with the real driver.
// Build: firmware/sim/build.sh.
//
// Paced to the wall clock: left alone simavr runs the 16 MHz core about 5.6x faster than real
// time on our CI box, so the sketch's millis() -- and with it the protocol watchdog -- ran fast
// in wall-clock terms, and a test script of slow host round trips under load tripped a 5 s
// watchdog in under 1 s of wall time. The simulated clock is now never ahead of the wall clock
// (it may fall behind on a loaded box, which only makes the watchdog later, never early).
#include <stdint.h>
#include <stdio.h>
#include <time.h>
#include <stdlib.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/parts/uart_pty.h>
int main(int argc, char **argv) {
  elf_firmware_t f = {{0}};
  if (argc < 2 || elf_read_firmware(argv[1], &f)) {
    fprintf(stderr, "usage: harness FILE.elf [atmega328p|atmega2560]\n");
    return 2;
  }
  const char *mcu = argc > 2 ? argv[2] : "atmega328p";
  avr_t *avr = avr_make_mcu_by_name(mcu);
  if (!avr) { fprintf(stderr, "harness: simavr has no core %s\n", mcu); return 2; }
  avr_init(avr);
  f.frequency = 16000000;
  avr_load_firmware(avr, &f);
  uart_pty_t pty;
  uart_pty_init(avr, &pty);
  uart_pty_connect(&pty, '0');
  fflush(stdout);
  struct timespec start, now;
  clock_gettime(CLOCK_MONOTONIC, &start);
  for (unsigned long steps = 0;; steps++) {
    int s = avr_run(avr);
    if (s == cpu_Done || s == cpu_Crashed) break;
    if (steps % 4096) continue;  // a clock read per ~0.3 ms of simulated time is plenty
    clock_gettime(CLOCK_MONOTONIC, &now);
    int64_t wall_ns = (int64_t)(now.tv_sec - start.tv_sec) * 1000000000 + (now.tv_nsec - start.tv_nsec);
    int64_t sim_ns = (int64_t)(avr->cycle * 1000000000.0 / avr->frequency);
    if (sim_ns > wall_ns) {
      struct timespec pause = {(time_t)((sim_ns - wall_ns) / 1000000000), (long)((sim_ns - wall_ns) % 1000000000)};
      nanosleep(&pause, NULL);
    }
  }
  uart_pty_stop(&pty);
  return 0;
}
