// ctsdr_drive: Arduino Nano (ATmega328P, 16 MHz) firmware for the CT-SDR insertion stage and drill.
//
// Opens in the Arduino IDE (board "Arduino Nano"); CI builds it with Debian's arduino-mk
// (see Makefile). The protocol is in docs/serial-protocol.md; every code comes from
// protocol_codes.h, which is generated from ctsdr_drive/protocol.py.
//
// Safety rules (the reason for most of the code): the board boots locked (ALARM NOT_HOMED)
// until HOME or ZERO; the comm watchdog stops host-commanded motion and the drill when no
// valid frame arrived for wd_ms; e-stop (byte 0x18, ESTOP frame or the button) latches;
// the AVR hardware watchdog resets the board (outputs off) if this loop ever hangs.
//
// Stops cannot wait for the main loop. The sketch has its own interrupt-driven UART driver
// instead of the core's Serial (which would block the loop while its 64-byte TX buffer is full
// and handles 0x18 only when the loop reads it): the receive interrupt stops the stage and the
// drill on 0x18 and starts the deceleration on '!' the moment the byte arrives; the e-stop
// button does the same from a pin-change interrupt (and the step timer checks its level every
// 100 us). The loop then does the bookkeeping (replies, state) in byte order. Output never
// blocks: a line that does not fit into the TX ring is not sent (a status line is owed and sent
// once there is room; see docs/serial-protocol.md, "Flow and overload"). Do not use `Serial` in
// this sketch: the core's USART interrupts would clash with ours (multiple definition of
// __vector_18 at link time).
//
// Pins (Nano):
//   D4 STEP -> R86 PUL+ (pulse 100 us, rising edge steps)   D5 DIR -> R86 DIR+ (high = +)
//   D6 DRILL_PWM (OC0A, 976 Hz) -> RC filter -> drill speed input, 0..5 V = 0..MAX_RPM
//   D8 DRILL_EN (high = drill relay on)
//   D9 LIMIT_MIN, D10 LIMIT_MAX, D12 ESTOP button: inputs with pull-up, switches normally closed
//      to GND; a HIGH pin (switch open, or a broken wire) is active: fail-safe
//   A0 joystick axis (centre 512; beyond +-256 = one 10 mm move at 1.5 mm/s)
// STEP is deliberately not on D2/D3 (INT0/INT1).

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <stdio.h>
#include <string.h>

#include "protocol_codes.h"

#define PIN_DRILL_PWM 6
#define PIN_DRILL_EN 8
#define PIN_LIMIT_MIN 9
#define PIN_LIMIT_MAX 10
#define PIN_ESTOP 12
#define PIN_JOY A0

#define STEP_BIT _BV(PD4)
#define DIR_BIT _BV(PD5)
#define LIMIT_MIN_BIT _BV(PB1)
#define LIMIT_MAX_BIT _BV(PB2)
#define ESTOP_BIT _BV(PB4)

#define JOY_MOVE_STEPS (10L * STEPS_PER_MM)
#define JOY_SPEED_SPS 600L
#define JOY_ACCEL_SPS2 4000L
#define STEP_THRESH ((uint32_t)STEP_TICK_HZ << 16)

#define RX_RING 128           // received bytes waiting for the loop (power of two)
#define RX_RESERVE 16         // its last slots take only the stop markers and RX_LOST
#define RX_LOST 0x00          // stands where bytes were dropped: that line fails its checks (rs)
#define TX_RING 256           // bytes waiting for the UART; uint8_t indexes wrap by themselves
#define TX_EVENT_RESERVE 48   // a status for '?' leaves this much room for done/alarm lines
#define STATUS_MAX 72         // longest status line with "*XX\n"
#define LINE_ROOM 160         // free TX bytes a frame needs before it is taken: its reply (at most
                              // banner + ok 0 = 109 bytes) and a done/alarm pair always fit

enum LineClass { LC_EVENT = 0, LC_REPLY, LC_STATUS };

enum IsrEvent { EV_NONE = 0, EV_TARGET, EV_STOPPED, EV_LIMIT, EV_HOMED };

// Reset cause, read before anything clears it (avr-libc's documented .init3 idiom).
uint8_t mcusr_at_boot __attribute__((section(".noinit")));
void read_mcusr(void) __attribute__((naked, used, section(".init3")));
void read_mcusr(void) {
  mcusr_at_boot = MCUSR;
  MCUSR = 0;
  wdt_disable();
}

// --- shared with the step ISR ---------------------------------------------------------------
volatile int32_t pos = 0;
volatile int32_t target = 0;
volatile int8_t dir = 1;
volatile uint32_t v_q16 = 0, vmax_q16 = 0, vmin_q16 = 0, dv_q16 = 0, acc_q16 = 0;
volatile int32_t accel_steps = 0;     // steps taken while speeding up = steps needed to slow down
volatile uint8_t running = 0, stopping = 0, homing = 0;
volatile uint8_t isr_event = EV_NONE;

// --- shared with the UART and pin-change interrupts ------------------------------------------
volatile uint8_t estop_latched = 0;   // set by any e-stop, at once; only RESET clears it
volatile uint8_t estop_was_running = 0;
volatile uint8_t estops_queued = 0, holds_queued = 0;   // stop markers in rx_ring not yet handled
volatile uint8_t hold_unqueued = 0;   // a '!' that found the ring full (its stop already began)
volatile uint8_t status_owed = 0;     // a status request that could not be answered yet
volatile uint8_t rx_lost = 0;
volatile uint8_t rx_ring[RX_RING];
volatile uint8_t rx_head = 0, rx_tail = 0;    // free-running; index with & (RX_RING - 1)
volatile uint8_t tx_ring[TX_RING];
volatile uint8_t tx_head = 0, tx_tail = 0;

// --- main-loop state ------------------------------------------------------------------------
uint8_t state = ST_ALARM;
uint8_t alarm = AL_NOT_HOMED;
uint8_t homed = 0;
int32_t soft_lo = 0, soft_hi = TRAVEL_STEPS;
uint16_t wd_ms = WATCHDOG_DEFAULT_MS;
uint8_t joy_locked = 0, joy_was_pushed = 0, joy_pushed = 0;
uint16_t last_seq = 0;
uint8_t have_cache = 0, cache_code = 0;
unsigned long last_frame_ms = 0, last_tick_ms = 0;
uint8_t done_after_reply = 0;         // a host move of no length: its done goes out after its ok
uint16_t done_after_reply_seq = 0;
uint8_t done_code_pending = E_OK;     // why a controlled stop happened (STOPPED or WATCHDOG)

struct Move { int32_t target; int32_t speed; int32_t accel; uint16_t seq; uint8_t host; };
Move motion = {0, 0, 0, 0, 0};
Move held = {0, 0, 0, 0, 0};
uint8_t have_held = 0;

float rpm = 0.0f;
int16_t rpm_target = 0, rpm_ramp = 1;

char rx[MAX_FRAME_LEN + 1];
uint8_t rx_len = 0, rx_overflow = 0;
char tx[128];

// --- e-stop at interrupt level ------------------------------------------------------------------
// Called with interrupts off (from an ISR or a noInterrupts() block). What analogWrite(6, 0) and
// digitalWrite(8, LOW) would do, without their function calls.
static inline void estop_now() {
  if (running) estop_was_running = 1;
  running = 0;
  v_q16 = 0;
  estop_latched = 1;
  TCCR0A &= ~_BV(COM0A1);             // D6: PWM off the pin
  PORTD &= ~_BV(PD6);
  PORTB &= ~_BV(PB0);                 // D8: drill relay off
}

volatile uint8_t estop_pin_seen = 0;  // the D12 level the last pin-change interrupt read

// Any change from the released state latches, also a press that was over before this ran (a
// pulse shorter than the interrupt latency reads released here, yet it changed the pin twice).
ISR(PCINT0_vect) {                    // D12 (PB4) changed: PCMSK0 has that pin alone
  uint8_t pressed = (PINB & ESTOP_BIT) != 0;
  if (pressed || !estop_pin_seen) estop_now();
  estop_pin_seen = pressed;
}

// --- step generation: one tick every 1/STEP_TICK_HZ s -----------------------------------------
ISR(TIMER1_COMPA_vect) {
  PORTD &= ~STEP_BIT;                 // end of the previous pulse (100 us wide)
  uint8_t pinb = PINB;
  if ((pinb & ESTOP_BIT) && !estop_latched) estop_now();   // backs up the pin-change interrupt
  if (!running) return;
  uint8_t min_hit = (pinb & LIMIT_MIN_BIT) != 0, max_hit = (pinb & LIMIT_MAX_BIT) != 0;
  if (homing && min_hit) { running = 0; v_q16 = 0; isr_event = EV_HOMED; return; }
  if ((dir < 0 && min_hit) || (dir > 0 && max_hit)) {
    running = 0; v_q16 = 0; isr_event = EV_LIMIT; return;
  }
  int32_t remaining = (target - pos) * dir;
  int8_t ramp = 0;
  if (stopping || remaining <= accel_steps) {
    if (v_q16 > vmin_q16 + dv_q16) { v_q16 -= dv_q16; ramp = -1; }
    else {
      v_q16 = vmin_q16;
      if (stopping) { running = 0; v_q16 = 0; isr_event = EV_STOPPED; return; }
    }
  } else if (v_q16 < vmax_q16) {
    v_q16 += dv_q16;
    if (v_q16 > vmax_q16) v_q16 = vmax_q16;
    ramp = 1;
  }
  acc_q16 += v_q16;
  if (acc_q16 >= STEP_THRESH) {
    acc_q16 -= STEP_THRESH;
    PORTD |= STEP_BIT;
    pos += dir;
    if (ramp > 0) accel_steps++;
    else if (ramp < 0 && accel_steps > 0) accel_steps--;
    if (pos == target) { running = 0; v_q16 = 0; isr_event = EV_TARGET; }   // homing: no switch found
  }
}

// --- UART: 115200 8N1, our own rings (no Serial, see the header) -----------------------------------
// Receive: stop bytes act here, at once; every byte (stop bytes as markers) goes to rx_ring so
// the loop handles it in arrival order. A byte that finds no room is dropped and RX_LOST put in
// its place as soon as there is room, so a damaged frame is answered rs, never executed.
ISR(USART_RX_vect) {
  uint8_t bad = UCSR0A & (_BV(FE0) | _BV(DOR0));
  uint8_t c = UDR0;
  uint8_t used = rx_head - rx_tail;
  if (c == OOB_ESTOP || c == OOB_HOLD) {
    if (c == OOB_ESTOP) estop_now();
    else if (running) stopping = 1;     // the loop records the hold (held target, state)
    if (used < RX_RING) {
      rx_ring[rx_head++ & (RX_RING - 1)] = c;
      if (c == OOB_ESTOP) estops_queued++; else holds_queued++;
    } else if (c == OOB_HOLD) {
      hold_unqueued = 1;                // (a lost 0x18 marker: estop_latched says it all)
    }
    return;
  }
  if (c == OOB_STATUS && !bad) {
    if (used < RX_RING - RX_RESERVE) rx_ring[rx_head++ & (RX_RING - 1)] = c;
    else status_owed = 1;               // coalesced, never lost
    return;
  }
  if (bad || used + 1 >= RX_RING - RX_RESERVE) { rx_lost = 1; return; }
  if (rx_lost) { rx_ring[rx_head++ & (RX_RING - 1)] = RX_LOST; rx_lost = 0; }
  rx_ring[rx_head++ & (RX_RING - 1)] = c;
}

ISR(USART_UDRE_vect) {
  if (tx_head == tx_tail) { UCSR0B &= ~_BV(UDRIE0); return; }
  UDR0 = tx_ring[tx_tail++];
}

void uart_begin() {
  UCSR0A = _BV(U2X0);                         // before UBRR0, as the core does (simavr takes
  UBRR0 = (F_CPU / 4 / BAUD_RATE - 1) / 2;    // the rate at the UBRR write); 16 at 16 MHz
  UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);         // 8N1
  UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

uint8_t tx_free() { return (uint8_t)(TX_RING - 1 - (uint8_t)(tx_head - tx_tail)); }

// --- output ---------------------------------------------------------------------------------
// Nothing waits for the UART. A line goes out whole or not at all. A frame is only taken from
// rx_ring once LINE_ROOM bytes are free (poll_serial), so its reply always fits; a status line
// for '?' is sent only with TX_EVENT_RESERVE bytes to spare, else it is owed (one line answers
// every request made meanwhile) and sent by loop() once there is room.
uint16_t tx_dropped = 0;              // lines that did not fit (never seen: LINE_ROOM)

bool send_sealed(const char *payload, uint8_t cls) {
  uint8_t n = strlen(payload);
  uint16_t need = n + 4 + (cls == LC_STATUS ? TX_EVENT_RESERVE : 0);
  if (tx_free() < need) {
    if (cls == LC_STATUS) status_owed = 1;
    else tx_dropped++;
    return false;
  }
  uint8_t cs = 0;
  static const char hex[] = "0123456789ABCDEF";
  uint8_t h = tx_head;
  for (uint8_t i = 0; i < n; ++i) { cs ^= (uint8_t)payload[i]; tx_ring[h++] = payload[i]; }
  tx_ring[h++] = '*';
  tx_ring[h++] = hex[cs >> 4];
  tx_ring[h++] = hex[cs & 15];
  tx_ring[h++] = '\n';
  noInterrupts();
  tx_head = h;
  UCSR0B |= _BV(UDRIE0);
  interrupts();
  return true;
}

uint8_t limit_bits() {
  uint8_t pinb = PINB, bits = 0;
  if (pinb & LIMIT_MIN_BIT) bits |= LIM_MIN;          // NC switches: HIGH = open = active
  if (pinb & LIMIT_MAX_BIT) bits |= LIM_MAX;
  if (pinb & ESTOP_BIT) bits |= LIM_ESTOP_BUTTON;
  return bits;
}

uint8_t watchdog_armed() { return (running && motion.host) || rpm > 0.0f || rpm_target > 0; }

// cls LC_STATUS for '?' (may be owed), LC_REPLY for Q (room was made before the frame was taken)
void send_status(uint8_t cls) {
  if (cls == LC_STATUS && tx_free() < STATUS_MAX + TX_EVENT_RESERVE) { status_owed = 1; return; }
  status_owed = 0;
  uint8_t flags = 0;
  if (homed) flags |= F_HOMED;
  if (joy_locked) flags |= F_JOY_LOCKED;
  if (rpm > 0.0f || rpm_target > 0) flags |= F_DRILL_ON;
  if (watchdog_armed()) flags |= F_WATCHDOG_ARMED;
  if (joy_pushed) flags |= F_JOY_ACTIVE;
  noInterrupts();
  int32_t p = pos;
  long v = running ? (long)((v_q16 + 32768UL) >> 16) * dir : 0;   // signed: + = insertion
  interrupts();
  snprintf(tx, sizeof tx, "st %s p=%ld v=%ld r=%d t=%d l=%u f=%u a=%u", STATE_NAMES[state], (long)p,
           v, (int)(rpm + 0.5f), rpm_target, limit_bits(), flags, alarm);
  send_sealed(tx, cls);
}

void format_banner() {
  uint8_t cause = RC_POWER;
  if (mcusr_at_boot & _BV(WDRF)) cause = RC_WATCHDOG;
  else if (mcusr_at_boot & _BV(BORF)) cause = RC_BROWNOUT;
  else if (mcusr_at_boot & _BV(EXTRF)) cause = RC_EXTERNAL;
  snprintf(tx, sizeof tx, "ctsdr proto=%d fw=%s spm=%ld vmax=%ld amax=%ld rpmmax=%ld travel=%ld reset=%s",
           PROTOCOL_VERSION, FIRMWARE_VERSION, STEPS_PER_MM, MAX_SPEED_SPS, MAX_ACCEL_SPS2, MAX_RPM,
           TRAVEL_STEPS, RESET_NAMES[cause]);
}

void send_code(const char *kind, uint16_t seq, int code) {
  if (code < 0) snprintf(tx, sizeof tx, "%s %u", kind, seq);
  else snprintf(tx, sizeof tx, "%s %u %d", kind, seq, code);
  send_sealed(tx, strcmp(kind, "done") ? LC_REPLY : LC_EVENT);
}

uint16_t next_seq(uint16_t s) { return s % (SEQ_MODULO - 1) + 1; }
void send_resend() { send_code("rs", next_seq(last_seq), -1); }

// --- drill ------------------------------------------------------------------------------------
void drill_output() {
  long duty = (long)(rpm * 255.0f / MAX_RPM + 0.5f);
  if (duty > 255) duty = 255;
  uint8_t on = rpm > 0.0f || rpm_target > 0;
  uint8_t sreg = SREG;
  noInterrupts();                     // an e-stop between the check and the writes is not undone
  if (estop_latched) estop_now();
  else {
    analogWrite(PIN_DRILL_PWM, (int)duty);
    digitalWrite(PIN_DRILL_EN, on ? HIGH : LOW);
  }
  SREG = sreg;
}

void drill_off() {
  rpm = 0.0f;
  rpm_target = 0;
  drill_output();
}

// --- motion -----------------------------------------------------------------------------------
uint8_t moving_state() {
  return state == ST_MOVING || state == ST_JOG || state == ST_HOMING || state == ST_HOLD;
}

void finish(uint8_t code, uint8_t keep_state) {
  done_code_pending = E_OK;
  if (state == ST_HOLD && code == E_STOPPED && have_held) return;   // held: target kept
  send_code("done", motion.seq, code);
  if (code == E_OK) have_held = 0;
  if (!keep_state && moving_state()) state = alarm == AL_NONE ? ST_IDLE : ST_ALARM;
}

void raise_alarm(uint8_t a) {
  drill_off();                        // nothing spins while the device is locked
  alarm = a;
  state = ST_ALARM;
  snprintf(tx, sizeof tx, "alarm %u", a);
  send_sealed(tx, LC_EVENT);
}

void start_move(int32_t tgt, int32_t speed, int32_t accel, uint16_t seq, uint8_t host, uint8_t st,
                uint8_t seek_home) {
  motion.target = tgt; motion.speed = speed; motion.accel = accel; motion.seq = seq; motion.host = host;
  if (tgt == pos) {
    // finished at once; a host frame's done follows its ok (accepted, then finished)
    if (host) { done_after_reply = 1; done_after_reply_seq = seq; }
    else send_code("done", seq, E_OK);
    state = ST_IDLE;
    return;
  }
  noInterrupts();
  target = tgt;
  dir = tgt > pos ? 1 : -1;
  if (dir > 0) PORTD |= DIR_BIT; else PORTD &= ~DIR_BIT;
  vmax_q16 = (uint32_t)speed << 16;
  vmin_q16 = (uint32_t)MIN_SPEED_SPS << 16;
  dv_q16 = (uint32_t)accel * 65536UL / STEP_TICK_HZ;
  v_q16 = vmin_q16;
  acc_q16 = 0;
  accel_steps = 0;
  stopping = 0;
  homing = seek_home;
  isr_event = EV_NONE;
  running = !estop_latched;           // an e-stop whose marker waits in rx_ring: nothing moves
  if (holds_queued || hold_unqueued) stopping = 1;   // a '!' that came after this frame
  interrupts();
  state = st;
}

void do_hold() {
  // EV_STOPPED pending: the '!' began this stop in the receive interrupt (handle_isr_event waits)
  if ((state == ST_MOVING || state == ST_JOG) && (running || isr_event == EV_STOPPED)) {
    held = motion;
    have_held = 1;
    stopping = 1;
    state = ST_HOLD;
  } else if (state == ST_HOMING) {
    stopping = 1;
  }
}

void handle_isr_event();

// The bookkeeping of an e-stop whose physical part (estop_now) may have happened already.
void do_estop() {
  handle_isr_event();                 // a move that reached its target before still says so
  noInterrupts();
  estop_now();
  uint8_t was_running = estop_was_running;
  estop_was_running = 0;
  isr_event = EV_NONE;
  interrupts();
  if (was_running || moving_state()) send_code("done", motion.seq, E_ESTOPPED);
  have_held = 0;
  drill_off();
  state = ST_ESTOP;
}

void handle_isr_event() {
  noInterrupts();
  uint8_t ev = isr_event;
  // a stop begun by a '!' the loop has not reached yet: it may become a hold (do_hold)
  if (ev == EV_STOPPED && (holds_queued || hold_unqueued)) ev = EV_NONE;
  else isr_event = EV_NONE;
  interrupts();
  switch (ev) {
    case EV_TARGET:
      // no switch within 1.25 x travel: the position is not trusted, so no RESET (also not
      // ESTOP + RESET) unlocks it; only HOME or ZERO
      if (homing) { homed = 0; finish(E_HOMING_FAILED, 1); raise_alarm(AL_HOMING_FAILED); }
      else finish(E_OK, 0);
      break;
    case EV_STOPPED:
      finish(done_code_pending != E_OK ? done_code_pending : E_STOPPED, 0);
      break;
    case EV_LIMIT:
      finish(E_LIMIT_HIT, 1);
      raise_alarm(AL_HARD_LIMIT);
      break;
    case EV_HOMED:
      noInterrupts(); pos = 0; interrupts();
      homed = 1; alarm = AL_NONE; state = ST_IDLE;
      finish(E_OK, 1);
      break;
    default:
      break;
  }
}

// --- commands -----------------------------------------------------------------------------------
struct CommandInfo { const char *name; uint8_t n_args; };
const CommandInfo COMMANDS[] = {
  {"HELLO", 0}, {"HB", 0}, {"Q", 0}, {"MOVA", 3}, {"MOVR", 3}, {"JOG", 2}, {"STOP", 0},
  {"HOLD", 0}, {"RESUME", 0}, {"HOME", 1}, {"ZERO", 0}, {"DRILL", 2}, {"DSTOP", 0},
  {"ESTOP", 0}, {"RESET", 0}, {"LIM", 2}, {"WDT", 1}, {"JOYLOCK", 1},
};

// One signed 32-bit decimal, -?[0-9]{1,10}, |value| < 2^31; returns the end or NULL.
const char *parse_int(const char *p, int32_t *out) {
  uint8_t neg = 0, digits = 0;
  uint32_t acc = 0;
  if (*p == '-') { neg = 1; ++p; }
  while (*p >= '0' && *p <= '9') {
    uint8_t d = *p - '0';
    if (++digits > 10) return NULL;
    if (acc > 214748364UL || (acc == 214748364UL && d > 7)) return NULL;
    acc = acc * 10 + d;
    ++p;
  }
  if (!digits) return NULL;
  *out = neg ? -(int32_t)acc : (int32_t)acc;
  return p;
}

uint8_t execute(const char *cmd, const char *argp, uint16_t seq) {
  int8_t idx = -1;
  for (uint8_t i = 0; i < sizeof COMMANDS / sizeof COMMANDS[0]; ++i)
    if (!strcmp(cmd, COMMANDS[i].name)) { idx = i; break; }
  if (!*cmd) return E_BAD_FRAME;
  if (idx < 0) return E_UNKNOWN_COMMAND;
  int32_t a[3] = {0, 0, 0};
  uint8_t n = 0;
  const char *p = argp;
  while (p && *p) {
    if (*p != ' ' || n >= 3) return E_BAD_ARGUMENT;
    p = parse_int(p + 1, &a[n]);
    if (!p) return E_BAD_ARGUMENT;
    ++n;
  }
  if (n != COMMANDS[idx].n_args) return E_BAD_ARGUMENT;
  const char *c = cmd;

  if (!strcmp(c, "HB") || !strcmp(c, "HELLO")) return E_OK;
  if (!strcmp(c, "Q")) { send_status(LC_REPLY); return E_OK; }
  if (!strcmp(c, "ESTOP")) { do_estop(); return E_OK; }
  if (!strcmp(c, "DSTOP")) { drill_off(); return E_OK; }
  if (!strcmp(c, "STOP")) {
    have_held = 0;
    if (running) stopping = 1;
    else if (state == ST_HOLD) { send_code("done", motion.seq, E_STOPPED); state = ST_IDLE; }
    return E_OK;
  }
  if (!strcmp(c, "RESET")) {
    if (state == ST_ESTOP) {
      if (limit_bits() & LIM_ESTOP_BUTTON) return E_LOCKED;
      noInterrupts();
      // a 0x18 that arrived after this frame, or a press just now, keeps the outputs latched
      if (!estops_queued && !(PINB & ESTOP_BIT)) estop_latched = 0;
      interrupts();
      if (homed) { state = ST_IDLE; alarm = AL_NONE; } else { state = ST_ALARM; alarm = AL_NOT_HOMED; }
      return E_OK;
    }
    if (state == ST_ALARM) {
      if (!homed || alarm == AL_NOT_HOMED || alarm == AL_HOMING_FAILED || alarm == AL_MCU_WATCHDOG)
        return E_LOCKED;
      if (running) return E_BUSY;
      state = ST_IDLE; alarm = AL_NONE;
    }
    return E_OK;
  }
  if (!strcmp(c, "WDT")) {
    if (a[0] < WATCHDOG_MIN_MS || a[0] > WATCHDOG_MAX_MS) return E_BAD_ARGUMENT;
    wd_ms = (uint16_t)a[0];
    return E_OK;
  }
  if (!strcmp(c, "JOYLOCK")) {
    if (a[0] != 0 && a[0] != 1) return E_BAD_ARGUMENT;
    joy_locked = (uint8_t)a[0];
    return E_OK;
  }
  if (state == ST_ESTOP) return E_LOCKED;
  if (!strcmp(c, "HOLD")) { do_hold(); return E_OK; }
  if (!strcmp(c, "DRILL")) {
    if (state == ST_ALARM) return E_LOCKED;
    if (a[0] < 0 || a[0] > MAX_RPM || a[1] < 1 || a[1] > MAX_RPM_RAMP) return E_RPM_LIMIT;
    rpm_target = (int16_t)a[0];
    rpm_ramp = (int16_t)a[1];
    drill_output();
    return E_OK;
  }
  if (!strcmp(c, "RESUME")) {
    if (state != ST_HOLD || running || !have_held) return E_NOT_HELD;
    have_held = 0;
    start_move(held.target, held.speed, held.accel, held.seq, held.host, ST_MOVING, 0);
    return E_OK;
  }
  // running without a moving state: the controlled stop after a watchdog alarm
  if (moving_state() || running) return E_BUSY;
  if (!strcmp(c, "ZERO")) {
    noInterrupts(); pos = 0; interrupts();
    homed = 1;
    if (state == ST_ALARM && (alarm == AL_NOT_HOMED || alarm == AL_HOMING_FAILED || alarm == AL_MCU_WATCHDOG)) {
      state = ST_IDLE; alarm = AL_NONE;
    }
    return E_OK;
  }
  if (!strcmp(c, "HOME")) {           // state before arguments, as for every command
    if (state == ST_ALARM && alarm != AL_NOT_HOMED && alarm != AL_HOMING_FAILED && alarm != AL_MCU_WATCHDOG)
      return E_LOCKED;
    if (a[0] < MIN_SPEED_SPS || a[0] > MAX_SPEED_SPS) return E_SPEED_LIMIT;
    start_move(pos - (TRAVEL_STEPS * 5) / 4, a[0], MAX_ACCEL_SPS2, seq, 1, ST_HOMING, 1);
    return E_OK;
  }
  if (!strcmp(c, "LIM")) {
    if (!(0 <= a[0] && a[0] <= a[1] && a[1] <= TRAVEL_STEPS)) return E_SOFT_LIMIT;
    soft_lo = a[0];
    soft_hi = a[1];
    return E_OK;
  }
  // MOVA, MOVR, JOG
  if (state == ST_ALARM) return E_LOCKED;
  int32_t speed, accel, tgt;
  if (!strcmp(c, "JOG")) {
    speed = a[0] < 0 ? -a[0] : a[0];
    accel = a[1];
    tgt = a[0] > 0 ? soft_hi : soft_lo;
  } else {
    speed = a[1];
    accel = a[2];
    if (strcmp(c, "MOVA") && (a[0] > TRAVEL_STEPS || a[0] < -TRAVEL_STEPS)) {
      if (speed < MIN_SPEED_SPS || speed > MAX_SPEED_SPS || accel < MIN_ACCEL_SPS2 || accel > MAX_ACCEL_SPS2)
        return E_SPEED_LIMIT;
      return E_SOFT_LIMIT;                 // and pos + a[0] cannot overflow below
    }
    tgt = !strcmp(c, "MOVA") ? a[0] : pos + a[0];
  }
  if (speed < MIN_SPEED_SPS || speed > MAX_SPEED_SPS || accel < MIN_ACCEL_SPS2 || accel > MAX_ACCEL_SPS2)
    return E_SPEED_LIMIT;
  if (tgt < soft_lo || tgt > soft_hi) return E_SOFT_LIMIT;
  // beyond the limit it jogs towards (LIM narrowed): never run the other way instead
  if (!strcmp(c, "JOG") && (a[0] > 0 ? tgt < pos : tgt > pos)) return E_SOFT_LIMIT;
  start_move(tgt, speed, accel, seq, 1, !strcmp(c, "JOG") ? ST_JOG : ST_MOVING, 0);
  return E_OK;
}

uint8_t hex_value(char ch) {
  if (ch >= '0' && ch <= '9') return ch - '0';
  if (ch >= 'A' && ch <= 'F') return ch - 'A' + 10;
  return 0xFF;
}

void handle_line(char *line, uint8_t len) {
  if (len < 4 || line[len - 3] != '*') { send_resend(); return; }
  uint8_t hi = hex_value(line[len - 2]), lo = hex_value(line[len - 1]);
  uint8_t cs = 0;
  for (uint8_t i = 0; i < len - 3; ++i) {
    if (line[i] < 0x20 || line[i] > 0x7E) { send_resend(); return; }
    cs ^= (uint8_t)line[i];
  }
  if (hi > 15 || lo > 15 || cs != ((hi << 4) | lo)) { send_resend(); return; }
  line[len - 3] = 0;
  // N<seq>, 1..4 digits
  if (line[0] != 'N') { send_resend(); return; }
  uint8_t i = 1;
  uint16_t seq = 0;
  while (line[i] >= '0' && line[i] <= '9' && i <= 4) { seq = seq * 10 + (line[i] - '0'); ++i; }
  if (i == 1 || (line[i] != ' ' && line[i] != 0)) { send_resend(); return; }
  char *cmd = line + i + (line[i] == ' ' ? 1 : 0);
  char *end = cmd;
  while (*end && *end != ' ') ++end;
  char saved = *end;
  *end = 0;
  if (!strcmp(cmd, "HELLO") && seq == 0) {
    // HELLO does not feed the watchdog: a host that keeps failing its handshake has lost
    // track of the device, and its HELLOs must not keep a move or the drill alive.
    format_banner();
    last_seq = 0;
    have_cache = 0;
    send_sealed(tx, LC_REPLY);
    send_code("ok", 0, -1);
    return;
  }
  // A stop is never refused nor taken for a retry: ESTOP acts whatever its seq and arguments;
  // the reply then follows the rules below (so a stale seq still answers err 2).
  if (!strcmp(cmd, "ESTOP")) do_estop();
  last_frame_ms = millis();
  if (seq == last_seq && have_cache) {          // a retry: answer again, never execute twice
    if (cache_code == E_OK) send_code("ok", seq, -1); else send_code("err", seq, cache_code);
    return;
  }
  if (seq != next_seq(last_seq)) { send_code("err", seq, E_SEQUENCE); return; }
  *end = saved;
  char args[MAX_FRAME_LEN + 1];
  strcpy(args, end);
  *end = 0;
  uint8_t code = execute(cmd, args, seq);
  last_seq = seq;
  cache_code = code;
  have_cache = 1;
  if (code == E_OK) send_code("ok", seq, -1); else send_code("err", seq, code);
  if (done_after_reply) { done_after_reply = 0; send_code("done", done_after_reply_seq, E_OK); }
}

// At most one ring's worth per call, so that loop() (and wdt_reset) comes round whatever the input.
// A newline (a frame to answer) waits in rx_ring until LINE_ROOM bytes are free in tx_ring: the
// loop goes on meanwhile, and what the stop bytes do physically has happened in the interrupt.
void poll_serial() {
  for (uint8_t budget = RX_RING; budget; --budget) {
    noInterrupts();
    if (rx_tail == rx_head) { interrupts(); break; }
    uint8_t c = rx_ring[rx_tail & (RX_RING - 1)];
    if (c == '\n' && tx_free() < LINE_ROOM) { interrupts(); break; }
    rx_tail++;
    if (c == OOB_ESTOP) estops_queued--;
    else if (c == OOB_HOLD) holds_queued--;
    interrupts();
    if (c == OOB_STATUS) send_status(LC_STATUS);
    else if (c == OOB_HOLD) do_hold();
    else if (c == OOB_ESTOP) do_estop();
    else if (c == '\n') {
      if (rx_overflow) send_resend();
      else if (rx_len > 0) { rx[rx_len] = 0; handle_line(rx, rx_len); }
      rx_len = 0;
      rx_overflow = 0;
    } else if (c == '\r') {
    } else if (rx_len >= MAX_FRAME_LEN) rx_overflow = 1;
    else rx[rx_len++] = (char)c;
    handle_isr_event();
  }
}

void every_10ms(unsigned long now) {
  float dt = (now - last_tick_ms) / 1000.0f;
  last_tick_ms = now;
  // drill ramp
  float goal = rpm_target, step = rpm_ramp * dt;
  if (rpm != goal) {
    if (fabs(goal - rpm) <= step) rpm = goal;
    else rpm += goal > rpm ? step : -step;
    drill_output();
  }
  // joystick: a push is one 10 mm move (paper, section II-B), never from a locked or busy state
  int x = analogRead(PIN_JOY) - 512;
  joy_pushed = x > 256 || x < -256;
  if (joy_pushed && !joy_was_pushed && !joy_locked && state == ST_IDLE) {
    int32_t tgt = pos + (x > 0 ? JOY_MOVE_STEPS : -JOY_MOVE_STEPS);
    if (tgt > soft_hi) tgt = soft_hi;
    if (tgt < soft_lo) tgt = soft_lo;
    start_move(tgt, JOY_SPEED_SPS, JOY_ACCEL_SPS2, 0, 0, ST_MOVING, 0);
  }
  joy_was_pushed = joy_pushed;
}

void setup() {
  PORTD &= ~STEP_BIT;
  DDRD |= STEP_BIT | DIR_BIT;
  pinMode(PIN_DRILL_EN, OUTPUT);
  digitalWrite(PIN_DRILL_EN, LOW);
  pinMode(PIN_DRILL_PWM, OUTPUT);
  analogWrite(PIN_DRILL_PWM, 0);
  pinMode(PIN_LIMIT_MIN, INPUT_PULLUP);
  pinMode(PIN_LIMIT_MAX, INPUT_PULLUP);
  pinMode(PIN_ESTOP, INPUT_PULLUP);
  uart_begin();
  noInterrupts();
  estop_pin_seen = (PINB & ESTOP_BIT) != 0;   // the level before any change
  PCMSK0 = _BV(PCINT4);                       // D12: the e-stop button
  PCICR |= _BV(PCIE0);
  TCCR1A = 0;
  TCCR1B = _BV(WGM12) | _BV(CS11);            // CTC, clk/8
  OCR1A = F_CPU / 8 / STEP_TICK_HZ - 1;
  TCNT1 = 0;
  TIMSK1 = _BV(OCIE1A);
  interrupts();
  if (mcusr_at_boot & _BV(WDRF)) alarm = AL_MCU_WATCHDOG;
  // A reset can cut a line the host was receiving: the newline ends that fragment, so the
  // banner that announces the reset starts a line of its own and passes its checksum.
  format_banner();
  tx_ring[tx_head++] = '\n';
  send_sealed(tx, LC_EVENT);
  last_frame_ms = last_tick_ms = millis();
  wdt_enable(WDTO_250MS);
}

void loop() {
  wdt_reset();
  poll_serial();
  handle_isr_event();
  noInterrupts();
  uint8_t hold_now = hold_unqueued;   // a '!' whose marker found rx_ring full
  hold_unqueued = 0;
  interrupts();
  if (hold_now) do_hold();
  unsigned long now = millis();
  noInterrupts();
  // the button, or a 0x18 whose marker found rx_ring full: latched, but not yet in the state
  uint8_t latched_unseen = estop_latched && !estops_queued;
  interrupts();
  if (((limit_bits() & LIM_ESTOP_BUTTON) || latched_unseen) && state != ST_ESTOP) do_estop();
  if (watchdog_armed() && state != ST_ESTOP && alarm != AL_COMM_WATCHDOG &&
      now - last_frame_ms > wd_ms) {
    if (running) { stopping = 1; done_code_pending = E_WATCHDOG; }
    else if (state == ST_HOLD) send_code("done", motion.seq, E_WATCHDOG);
    have_held = 0;
    raise_alarm(AL_COMM_WATCHDOG);
  }
  if (status_owed && tx_free() >= STATUS_MAX + TX_EVENT_RESERVE) send_status(LC_STATUS);
  if (now - last_tick_ms >= 10) every_10ms(now);
}
