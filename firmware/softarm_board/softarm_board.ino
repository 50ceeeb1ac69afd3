// softarm pressure board: an Arduino Uno (or Mega) driving N Proportion-Air QB3 regulators,
// one per muscle. N is fixed at compile time: N_CHANNELS, default 2 (the paper's arm);
// build with -DN_CHANNELS=4 for a four-muscle rig (firmware/README.md).
//
// Speaks the line protocol of docs/protocol.md (framed lines, sequence number, CRC-8/SMBus).
// core/devices/emulator.py is the same state machine in Python and the executable specification;
// keep the two in step (constants, error codes, reply formats).
//
// Wiring (see firmware/README.md): channel k's PWM pin PWM_PIN[k-1] -> RC low-pass (+ op-amp to
// 0-10 V) -> QB3 command input; its QB3 monitor output (via divider to 0-5 V) -> MON_PIN[k-1].
//   Uno:  PWM D9 D10 D3 D11 D5 D6, monitor A0..A5 (6 channels at most)
//   Mega: PWM D11 D12 D2 D3 D5 D6 D7 D8, monitor A0..A7 (8 channels)
//
// Safety: boots vented (PWM 0 before the serial port even opens); SET beyond a channel's
// configured maximum is refused, never clamped; a watchdog vents every channel and latches
// FAULT when no valid command arrives for watchdog_ms while armed; measured pressure above
// max + 3 kPa vents and latches too. Only ARM clears a latched fault.

#include <Arduino.h>
#include <avr/wdt.h>
#include <stdlib.h>
#include <string.h>

#ifndef N_CHANNELS
#define N_CHANNELS 2
#endif

#define STR_(x) #x
#define STR(x) STR_(x)
#define FW_NAME "softarm-board"
#define FW_VERSION "3.0.0"
#define PROTO_VERSION "3"
#define IDENTITY FW_NAME " " FW_VERSION " " PROTO_VERSION " " STR(N_CHANNELS)
// Longest line either way, newline excluded (protocol.MAX_LINE_BYTES): the READ reply of 8
// channels is at most 198 bytes (protocol.read_reply_bytes).
#define MAX_LINE 200
// Words a command may have (protocol.max_words): 8, or SET/PWM's N + 1 and one over where
// that is more (so that one value too many is answered want-N).
#define MAX_WORDS (N_CHANNELS + 2 > 8 ? N_CHANNELS + 2 : 8)

// Pin tables: channel 1 first. Channels 1-2 keep the two-channel board's D9/D10 and A0/A1.
#if defined(__AVR_ATmega2560__) || defined(__AVR_ATmega1280__)
// Mega: Timer1 (D11, D12), Timer3 (D2, D3, D5), Timer4 (D6, D7, D8), all set to 31.4 kHz.
#define PIN_COUNT 8
static const uint8_t PWM_PIN[PIN_COUNT] = {11, 12, 2, 3, 5, 6, 7, 8};
static const uint8_t MON_PIN[PIN_COUNT] = {A0, A1, A2, A3, A4, A5, A6, A7};
#elif defined(__AVR_ATmega328P__)
// Uno: Timer1 (D9, D10) and Timer2 (D3, D11) set to 31.4 kHz; D5, D6 are Timer0, which also
// runs millis(), so they stay at 977 Hz and need a slower filter (firmware/README.md).
#define PIN_COUNT 6
static const uint8_t PWM_PIN[PIN_COUNT] = {9, 10, 3, 11, 5, 6};
static const uint8_t MON_PIN[PIN_COUNT] = {A0, A1, A2, A3, A4, A5};
#else
#error "softarm_board: no pin table for this MCU (Uno/ATmega328P and Mega/ATmega2560 only)"
#endif

#if N_CHANNELS < 1 || N_CHANNELS > PIN_COUNT
#error "N_CHANNELS must lie in 1..PIN_COUNT: this board has PWM and ADC pins for fewer channels"
#endif
static_assert(N_CHANNELS >= 1 && N_CHANNELS <= sizeof(PWM_PIN) / sizeof(PWM_PIN[0]),
              "N_CHANNELS exceeds the PWM pin table");
static_assert(sizeof(MON_PIN) == sizeof(PWM_PIN), "one monitor pin per PWM pin");
static_assert(N_CHANNELS <= 9, "channel numbers are one digit on the wire");

static const float HARD_MAX_KPA = 100.0;
// The most kPa a channel's full PWM range or monitor full scale may stand for
// (protocol.MAX_SCALE_KPA): keeps every READ number within 9 characters.
static const float MAX_SCALE_KPA = 1000.0;
static const float OVERPRESSURE_MARGIN_KPA = 3.0;
static const unsigned int WATCHDOG_MIN_MS = 20;
static const unsigned int WATCHDOG_MAX_MS = 5000;
static const int ADC_COUNTS = 1023;
static const unsigned long SAMPLE_MS = 2;

struct Channel {
  float max_kpa;
  float pwm_zero;
  float pwm_per_kpa;
  float mon_zero;
  float mon_kpa_per_count;
  float setpoint_kpa;
  uint8_t pwm;
  int adc;
};

enum State { VENTED, ARMED, FAULTED };
static const char *const STATE_NAME[] = {"VENTED", "ARMED", "FAULT"};

static Channel ch[N_CHANNELS];
static State state = VENTED;
static char reason[16] = "-";
static unsigned int watchdog_ms = 500;
static unsigned long last_valid_ms = 0;
static unsigned long last_sample_ms = 0;

static char rx[MAX_LINE + 2];
static uint8_t rx_len = 0;
static bool rx_overflow = false;

static char reply[MAX_LINE];
static uint8_t reply_len = 0;

// ---- output helpers -----------------------------------------------------------------------

static uint8_t crc8(const char *data, uint8_t n) {
  uint8_t crc = 0;
  for (uint8_t i = 0; i < n; i++) {
    crc ^= (uint8_t)data[i];
    for (uint8_t b = 0; b < 8; b++) crc = (crc & 0x80) ? (uint8_t)((crc << 1) ^ 0x07) : (uint8_t)(crc << 1);
  }
  return crc;
}

static const char HEX_DIGITS[] = "0123456789ABCDEF";

static void reply_begin() { reply_len = 0; reply[0] = '\0'; }

// The payload may use the line less "#SS " and "*CC" (7 bytes).
static void reply_str(const char *s) {
  while (*s && reply_len < MAX_LINE - 7) reply[reply_len++] = *s++;
  reply[reply_len] = '\0';
}

static void reply_word(const char *s) {
  if (reply_len) reply_str(" ");
  reply_str(s);
}

static void reply_kpa(float v) {
  char buf[16];
  if (v > -0.0005 && v < 0.0005) v = 0.0;  // no "-0.000"
  dtostrf(v, 0, 3, buf);
  reply_word(buf);
}

static void reply_uint(unsigned long v) {
  char buf[12];
  ultoa(v, buf, 10);
  reply_word(buf);
}

// "#SS payload*CC\n"; the CRC covers "SS payload".
static void send_frame(uint8_t seq) {
  char head[4] = {'#', HEX_DIGITS[seq >> 4], HEX_DIGITS[seq & 15], ' '};
  uint8_t crc = crc8(head + 1, 3);
  for (uint8_t i = 0; i < reply_len; i++) {
    crc ^= (uint8_t)reply[i];
    for (uint8_t b = 0; b < 8; b++) crc = (crc & 0x80) ? (uint8_t)((crc << 1) ^ 0x07) : (uint8_t)(crc << 1);
  }
  char tail[4] = {'*', HEX_DIGITS[crc >> 4], HEX_DIGITS[crc & 15], '\n'};
  Serial.write(head, 4);
  Serial.write(reply, reply_len);
  Serial.write(tail, 4);
}

static void send_error(uint8_t seq, const char *code, const char *detail) {
  reply_begin();
  reply_word("ERR");
  reply_word(code);
  reply_word(detail);
  send_frame(seq);
}

// ---- outputs --------------------------------------------------------------------------------

static void write_outputs() {
  for (uint8_t i = 0; i < N_CHANNELS; i++) analogWrite(PWM_PIN[i], ch[i].pwm);
}

static void vent_outputs() {
  for (uint8_t i = 0; i < N_CHANNELS; i++) {
    ch[i].setpoint_kpa = 0.0;
    ch[i].pwm = 0;
  }
  write_outputs();
}

static float measured_kpa(const Channel &c) { return ((float)c.adc - c.mon_zero) * c.mon_kpa_per_count; }

static void trip(const char *why) {
  vent_outputs();
  state = FAULTED;
  strncpy(reason, why, sizeof(reason) - 1);
  reason[sizeof(reason) - 1] = '\0';
  reply_begin();
  reply_word("FAULT");
  reply_word(reason);
  send_frame(0);
}

// ---- parsing --------------------------------------------------------------------------------

static bool is_hex2(const char *s) {
  for (uint8_t i = 0; i < 2; i++)
    if (!((s[i] >= '0' && s[i] <= '9') || (s[i] >= 'A' && s[i] <= 'F'))) return false;
  return true;
}

static uint8_t hex_val(char c) { return (c <= '9') ? c - '0' : c - 'A' + 10; }

// Protocol number: optional '-', 1-6 digits, optional '.' and 1-6 digits. No exponent, nan, inf.
static bool parse_decimal(const char *s, float *out) {
  const char *p = s;
  if (*p == '-') p++;
  uint8_t n = 0;
  while (*p >= '0' && *p <= '9') { p++; n++; }
  if (n < 1 || n > 6) return false;
  if (*p == '.') {
    p++;
    n = 0;
    while (*p >= '0' && *p <= '9') { p++; n++; }
    if (n < 1 || n > 6) return false;
  }
  if (*p != '\0') return false;
  *out = (float)atof(s);
  return true;
}

static bool parse_uint(const char *s, unsigned long max, unsigned long *out) {
  if (!*s) return false;
  unsigned long v = 0;
  uint8_t n = 0;
  for (const char *p = s; *p; p++, n++) {
    if (*p < '0' || *p > '9' || n >= 6) return false;
    v = v * 10 + (unsigned long)(*p - '0');
  }
  if (v > max) return false;
  *out = v;
  return true;
}

// ---- commands -------------------------------------------------------------------------------
// Each returns NULL on success (reply[] holds "OK ...") or sets the error and returns its code.

static const char *err_detail;

#define REFUSE(code, detail) do { err_detail = (detail); return (code); } while (0)

// "<prefix><k>" for channel index i (k = i + 1, one digit) in a static buffer.
static const char *with_channel(const char *prefix, uint8_t i) {
  static char buf[16];
  strncpy(buf, prefix, sizeof(buf) - 2);
  buf[sizeof(buf) - 2] = '\0';
  uint8_t n = strlen(buf);
  buf[n] = (char)('1' + i);
  buf[n + 1] = '\0';
  return buf;
}

// "want-<n>" for an arity error.
static const char *want_args(uint8_t n) {
  static char buf[8];
  strcpy(buf, "want-");
  utoa(n, buf + 5, 10);
  return buf;
}

static const char *require_armed() {
  if (state == FAULTED) {
    static char buf[24];
    strcpy(buf, "FAULT-");
    strncat(buf, reason, sizeof(buf) - 7);
    REFUSE("STATE", buf);
  }
  if (state != ARMED) REFUSE("STATE", STATE_NAME[state]);
  return NULL;
}

static const char *cmd_hello(uint8_t argc, char **argv) {
  (void)argv;
  if (argc != 0) REFUSE("ARG", "want-0");
  reply_begin();
  reply_word("OK HELLO " IDENTITY);
  return NULL;
}

static const char *cmd_cfg(uint8_t argc, char **argv) {
  if (argc != 6) REFUSE("ARG", "want-6");
  if (state == ARMED) REFUSE("STATE", "ARMED");
  // Exactly one digit 1..N: no sign, no leading zero (the emulator compares the text too).
  if (!(argv[0][0] >= '1' && argv[0][0] < '1' + N_CHANNELS && argv[0][1] == '\0')) REFUSE("ARG", "channel");
  float v[5];
  for (uint8_t i = 0; i < 5; i++)
    if (!parse_decimal(argv[i + 1], &v[i])) REFUSE("ARG", "number");
  if (!(v[0] > 0 && v[0] <= HARD_MAX_KPA)) REFUSE("RANGE", "max");
  if (!(v[1] >= 0 && v[1] <= 255 && v[2] > 0 && v[1] + v[0] * v[2] <= 255 && v[2] * MAX_SCALE_KPA >= 255))
    REFUSE("RANGE", "pwm-map");
  if (!(v[3] >= 0 && v[3] <= ADC_COUNTS && v[4] > 0 && v[4] * ADC_COUNTS <= MAX_SCALE_KPA)) REFUSE("RANGE", "monitor");
  Channel &c = ch[argv[0][0] - '1'];
  c.max_kpa = v[0];
  c.pwm_zero = v[1];
  c.pwm_per_kpa = v[2];
  c.mon_zero = v[3];
  c.mon_kpa_per_count = v[4];
  reply_begin();
  reply_word("OK CFG");
  for (uint8_t i = 0; i < 6; i++) reply_word(argv[i]);
  return NULL;
}

static const char *cmd_arm(uint8_t argc, char **argv) {
  if (argc != 1) REFUSE("ARG", "want-1");
  unsigned long ms;
  if (!parse_uint(argv[0], WATCHDOG_MAX_MS, &ms) || ms < WATCHDOG_MIN_MS) REFUSE("ARG", "watchdog-ms");
  watchdog_ms = (unsigned int)ms;
  vent_outputs();
  state = ARMED;
  strcpy(reason, "-");
  reply_begin();
  reply_word("OK ARM");
  reply_uint(watchdog_ms);
  return NULL;
}

static const char *cmd_set(uint8_t argc, char **argv) {
  if (argc != N_CHANNELS) REFUSE("ARG", want_args(N_CHANNELS));
  float v[N_CHANNELS];
  for (uint8_t i = 0; i < N_CHANNELS; i++)
    if (!parse_decimal(argv[i], &v[i])) REFUSE("ARG", "number");
  const char *e = require_armed();
  if (e) return e;
  // All or nothing: the first channel out of its range refuses the whole command.
  for (uint8_t i = 0; i < N_CHANNELS; i++)
    if (!(v[i] >= 0 && v[i] <= ch[i].max_kpa)) REFUSE("RANGE", with_channel("ch", i));
  for (uint8_t i = 0; i < N_CHANNELS; i++) {
    float duty = ch[i].pwm_zero + v[i] * ch[i].pwm_per_kpa + 0.5;
    ch[i].setpoint_kpa = v[i];
    ch[i].pwm = (uint8_t)(duty < 0 ? 0 : (duty > 255 ? 255 : duty));
  }
  write_outputs();
  reply_begin();
  reply_word("OK SET");
  for (uint8_t i = 0; i < N_CHANNELS; i++) reply_kpa(ch[i].setpoint_kpa);
  return NULL;
}

static const char *cmd_pwm(uint8_t argc, char **argv) {
  if (argc != N_CHANNELS) REFUSE("ARG", want_args(N_CHANNELS));
  unsigned long d[N_CHANNELS];
  for (uint8_t i = 0; i < N_CHANNELS; i++)
    if (!parse_uint(argv[i], 255, &d[i])) REFUSE("ARG", "duty");
  const char *e = require_armed();
  if (e) return e;
  reply_begin();
  reply_word("OK PWM");
  for (uint8_t i = 0; i < N_CHANNELS; i++) {
    ch[i].pwm = (uint8_t)d[i];
    float sp = ((float)d[i] - ch[i].pwm_zero) / ch[i].pwm_per_kpa;
    ch[i].setpoint_kpa = sp > 0 ? sp : 0.0;
    reply_uint(d[i]);
  }
  write_outputs();
  return NULL;
}

// READ's fields after its first two words: setpoints, measured pressures, state, reason,
// uptime.
static void reply_reading() {
  for (uint8_t i = 0; i < N_CHANNELS; i++) reply_kpa(ch[i].setpoint_kpa);
  for (uint8_t i = 0; i < N_CHANNELS; i++) reply_kpa(measured_kpa(ch[i]));
  reply_word(STATE_NAME[state]);
  reply_word(reason);
  reply_uint(millis());
}

static const char *cmd_read(uint8_t argc, char **argv) {
  (void)argv;
  if (argc != 0) REFUSE("ARG", "want-0");
  reply_begin();
  reply_word("OK READ");
  reply_reading();
  return NULL;
}

// Protocol 3: SET answered with READ's fields, so a control period is one command on the
// wire (84 bytes a period for N = 2 instead of SET and READ's 124). Refused as SET is.
static const char *cmd_setr(uint8_t argc, char **argv) {
  const char *e = cmd_set(argc, argv);
  if (e) return e;
  reply_begin();
  reply_word("OK SETR");
  reply_reading();
  return NULL;
}

static const char *cmd_vent(uint8_t argc, char **argv) {
  (void)argv;
  if (argc != 0) REFUSE("ARG", "want-0");
  vent_outputs();
  if (state == ARMED) state = VENTED;
  reply_begin();
  reply_word("OK VENT");
  return NULL;
}

struct Command {
  const char *name;
  const char *(*fn)(uint8_t, char **);
};

static const Command COMMANDS[] = {
    {"HELLO", cmd_hello}, {"CFG", cmd_cfg}, {"ARM", cmd_arm},   {"SET", cmd_set},
    {"PWM", cmd_pwm},     {"READ", cmd_read}, {"VENT", cmd_vent},  {"SETR", cmd_setr},
};

// One complete line (no newline) -> exactly one reply frame.
static void handle_line(char *line, uint8_t n) {
  while (n && line[n - 1] == '\r') line[--n] = '\0';
  // feed() keeps MAX_LINE + 1 bytes so that a "\r" fits: a line one byte over without it is too long.
  if (n > MAX_LINE) { send_error(0, "FRAME", "too-long"); return; }
  for (uint8_t i = 0; i < n; i++)
    if (line[i] < 0x20 || line[i] > 0x7E) { send_error(0, "FRAME", "non-printable"); return; }
  if (n < 8 || line[0] != '#' || line[n - 3] != '*' || line[3] != ' ') { send_error(0, "FRAME", "shape"); return; }
  if (!is_hex2(line + 1)) { send_error(0, "FRAME", "bad-seq"); return; }
  uint8_t seq = (uint8_t)(hex_val(line[1]) << 4 | hex_val(line[2]));
  if (!is_hex2(line + n - 2)) { send_error(seq, "FRAME", "bad-crc-field"); return; }
  for (uint8_t i = 1; i < n - 3; i++)
    if (line[i] == '#' || line[i] == '*') { send_error(seq, "FRAME", "stray-marker"); return; }
  uint8_t want = (uint8_t)(hex_val(line[n - 2]) << 4 | hex_val(line[n - 1]));
  if (crc8(line + 1, n - 4) != want) { send_error(seq, "CRC", "mismatch"); return; }
  line[n - 3] = '\0';
  char *payload = line + 4;
  uint8_t plen = n - 7;
  if (plen == 0 || payload[0] == ' ' || payload[plen - 1] == ' ' || strstr(payload, "  ")) {
    send_error(seq, "FRAME", "empty-word");
    return;
  }
  char *words[MAX_WORDS];
  uint8_t count = 0;
  for (char *w = strtok(payload, " "); w; w = strtok(NULL, " ")) {
    if (count == MAX_WORDS) { send_error(seq, "ARG", "too-many"); return; }
    words[count++] = w;
  }
  for (uint8_t i = 0; i < sizeof(COMMANDS) / sizeof(COMMANDS[0]); i++) {
    if (strcmp(words[0], COMMANDS[i].name) == 0) {
      const char *code = COMMANDS[i].fn(count - 1, words + 1);
      if (code) { send_error(seq, code, err_detail); return; }
      last_valid_ms = millis();  // only executed commands feed the watchdog
      send_frame(seq);
      return;
    }
  }
  char name[13];
  strncpy(name, words[0], 12);
  name[12] = '\0';
  send_error(seq, "CMD", name);
}

static void feed(char c) {
  if (c == '\n') {
    if (rx_overflow) send_error(0, "FRAME", "too-long");
    else {
      uint8_t n = rx_len;
      while (n && rx[n - 1] == '\r') n--;
      if (n) { rx[rx_len] = '\0'; handle_line(rx, rx_len); }
    }
    rx_len = 0;
    rx_overflow = false;
  } else if (!rx_overflow) {
    rx[rx_len++] = c;
    if (rx_len > MAX_LINE + 1) { rx_overflow = true; rx_len = 0; }
  }
}

// ---- setup / loop ---------------------------------------------------------------------------

void setup() {
  wdt_disable();  // a watchdog reset leaves it enabled; keep the bootloader from looping
  for (uint8_t i = 0; i < N_CHANNELS; i++) {
    pinMode(PWM_PIN[i], OUTPUT);
    ch[i].max_kpa = 30.0;
    ch[i].pwm_zero = 0.0;
    ch[i].pwm_per_kpa = 8.5;
    ch[i].mon_zero = 0.0;
    ch[i].mon_kpa_per_count = 50.0 / 1023.0;
  }
  vent_outputs();  // boot vented, before anything else
  // PWM timers at 31.4 kHz phase-correct 8-bit (prescaler 1) so the RC filter smooths to a true
  // analog level. Never Timer0: it runs millis(), and with it the protocol watchdog.
#if PIN_COUNT == 8
  TCCR1B = (TCCR1B & 0b11111000) | 0x01;  // D11, D12
  TCCR3B = (TCCR3B & 0b11111000) | 0x01;  // D2, D3, D5
  TCCR4B = (TCCR4B & 0b11111000) | 0x01;  // D6, D7, D8
#else
  TCCR1B = (TCCR1B & 0b11111000) | 0x01;  // D9, D10
#if N_CHANNELS > 2
  TCCR2B = (TCCR2B & 0b11111000) | 0x01;  // D3, D11
#endif
#endif
  Serial.begin(115200);
  state = VENTED;
  last_valid_ms = last_sample_ms = millis();
  reply_begin();
  reply_word("READY " IDENTITY);
  send_frame(0);
  wdt_enable(WDTO_250MS);  // the MCU's own watchdog: a hung sketch resets into the vented boot
}

void loop() {
  wdt_reset();
  while (Serial.available() > 0) feed((char)Serial.read());
  unsigned long now = millis();
  if (now - last_sample_ms >= SAMPLE_MS) {
    last_sample_ms = now;
    for (uint8_t i = 0; i < N_CHANNELS; i++) ch[i].adc = analogRead(MON_PIN[i]);
  }
  if (state == ARMED) {
    for (uint8_t i = 0; i < N_CHANNELS; i++) {
      if (measured_kpa(ch[i]) > ch[i].max_kpa + OVERPRESSURE_MARGIN_KPA) {
        trip(with_channel("overpressure", i));
        break;
      }
    }
  }
  if (state == ARMED && now - last_valid_ms > watchdog_ms) trip("watchdog");
}
