// Run the compiled sketch (an ATmega328P at 16 MHz) under simavr with UART0 on a pty, the
// symlink /tmp/simavr-uart0; tests/test_board_firmware.py drives it with the real driver.
// Build: firmware/sim/build.sh. simavr runs faster than real time (about 2x here), so the
// firmware's millis() -- and its watchdog -- run fast in wall-clock terms.
#include <stdio.h>
#include <stdlib.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/parts/uart_pty.h>
int main(int argc, char **argv) {
  elf_firmware_t f = {{0}};
  if (argc < 2 || elf_read_firmware(argv[1], &f)) { fprintf(stderr, "usage: harness FILE.elf\n"); return 2; }
  avr_t *avr = avr_make_mcu_by_name("atmega328p");
  if (!avr) return 2;
  avr_init(avr);
  f.frequency = 16000000;
  avr_load_firmware(avr, &f);
  uart_pty_t pty;
  uart_pty_init(avr, &pty);
  uart_pty_connect(&pty, '0');
  fflush(stdout);
  for (;;) { int s = avr_run(avr); if (s == cpu_Done || s == cpu_Crashed) break; }
  uart_pty_stop(&pty);
  return 0;
}
