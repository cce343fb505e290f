/* ctsdr_fil: firmware-in-the-loop harness for the ctsdr drive firmware under simavr.
 *
 * Loads the compiled sketch (ELF) into a simulated ATmega328P at 16 MHz, bridges its UART to
 * a pseudo-terminal of its own and points LINK (our own symlink) at it. Not simavr's uart_pty
 * part: its thread moves bytes from the pty to the UART only when select() wakes it, and with
 * a partly moved read buffer it waits for nothing but output, so a long line the firmware did
 * not answer yet (no output) stopped all further input for good (and it overwrote the shared
 * /tmp/simavr-uart0). Here the main loop tops up the UART's input FIFO every simulated
 * millisecond; the UART model delivers one byte per 87 us from it, as a real line does. It plays the machine around the
 * Nano: counts STEP edges with DIR, opens the limit switches from the carriage position the
 * steps imply, holds the e-stop button and joystick, and reads the drill output (PWM duty of
 * OC0A and the DRILL_EN pin). Simulated time is paced to the wall clock unless --free, and never
 * runs faster than real time (after a stall it falls behind rather than catching up).
 *
 *   ctsdr_fil FIRMWARE.elf LINK [--free] [--start-steps N] [--max-switch N]
 *
 * stdin, one command per line:  stat | estop 0|1 | adc MILLIVOLTS | reset | clear | quit |
 *                               cut | restore (the data link goes away while the MCU runs on:
 *                               pty and LINK vanish; restore: a new pty behind LINK, no reset) |
 *                               poke ADDR BYTE (one byte of data memory, e.g. a variable that
 *                               avr-nm names, to reach a state without replaying hours of input)
 * stdout: "pty <path>" once ready; "stat k=v ..." per stat (times in simulated seconds, -1 = never;
 *         rx = last byte received, nl = last newline received, i.e. the end of the last frame,
 *         x18 / hold = when the MCU took the last 0x18 / '!' byte from its UART (simavr queues
 *         bytes from the pty in its own FIFO first, so rx is earlier under a burst: the UART
 *         delivers one byte per 87 us), tx = last byte the firmware sent, hold_steps = STEP edges counted at that '!', press = last e-stop button press; the
 *         drill-off time duty_off is exact to the cycle, the PWM duty is looked at after every
 *         instruction).
 *
 * Build: gcc -O2 -o ctsdr_fil ctsdr_fil.c $(pkg-config --cflags --libs simavr) -lutil
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <termios.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_adc.h>
#include <simavr/avr_extint.h>
#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>

#define F_CPU 16000000ULL
#define REG_PORTB 0x25
#define REG_PORTD 0x2B
#define REG_TCCR0A 0x44
#define REG_OCR0A 0x47
#define REG_WDTCSR 0x60

static avr_t *avr;
static int pty_master = -1;
static int pty_slave = -1;             /* kept open: reads never see EIO while no host has it open */
static const char *link_path;          /* LINK: our symlink to the current pty */
static char pty_name[256];
static uint8_t host_buf[4096];           /* bytes read from the pty, not yet in the UART */
static size_t host_len = 0, host_done = 0;
static avr_irq_t *uart_in;
static avr_irq_t *pin_limit_min, *pin_limit_max, *pin_estop, *adc0;

static long start_steps = 2000, max_switch = 32400;
static int dir_level = 0, step_level = 0, en_level = 0;
static unsigned long steps = 0;
static long net = 0;
static long long first_step = -1, last_step = -1, en_fall = -1, duty_off = -1, last_rx = -1, last_nl = -1;
static long long last_x18 = -1, last_hold = -1, last_press = -1, last_tx = -1;
static unsigned long hold_steps = 0;     /* STEP edges counted when the last '!' was taken */
static avr_uart_t *uart0;
static unsigned rx_read;
static int duty = 0, min_level = -1, max_level = -1, estop_pressed = 0;

static double sim_s(long long cycle) { return cycle < 0 ? -1.0 : (double)cycle / F_CPU; }

/* simavr 1.6 re-drives every input pin with PORT=1 (pull-up) high on each PORTB write unless
 * the port has an "external" value for it: declare ours, so the firmware's digitalWrite on
 * D8 cannot release a pressed e-stop or an open limit switch. */
static void declare_external(void) {
  avr_ioport_external_t ext;
  ext.name = 'B';
  ext.mask = (1 << 1) | (1 << 2) | (1 << 4);
  ext.value = (min_level > 0 ? 1 << 1 : 0) | (max_level > 0 ? 1 << 2 : 0) | (estop_pressed ? 1 << 4 : 0);
  avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('B'), &ext);
}

static void drive_switches(void) {
  long phys = start_steps + net;
  int min_now = phys <= 0, max_now = phys >= max_switch;   /* NC switch opens: pin HIGH = active */
  if (min_now != min_level || max_now != max_level) {
    min_level = min_now;
    max_level = max_now;
    declare_external();
    avr_raise_irq(pin_limit_min, min_now);
    avr_raise_irq(pin_limit_max, max_now);
  }
}

static void step_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  int v = value ? 1 : 0;
  if (v && !step_level) {
    steps++;
    net += dir_level ? 1 : -1;
    if (first_step < 0) first_step = (long long)avr->cycle;
    last_step = (long long)avr->cycle;
    drive_switches();
  }
  step_level = v;
}

static void dir_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  dir_level = value ? 1 : 0;
}

static void en_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  int v = value ? 1 : 0;
  if (!v && en_level) en_fall = (long long)avr->cycle;
  en_level = v;
}

/* Every byte the firmware receives; a newline ends a frame (out-of-band bytes never are one). */
static void rx_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  last_rx = (long long)avr->cycle;
  if ((value & 0xFF) == '\n') last_nl = (long long)avr->cycle;
}

/* Every byte the firmware sends (when its UART hands it on). */
static void tx_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  last_tx = (long long)avr->cycle;
  uint8_t b = (uint8_t)value;
  if (pty_master >= 0 && write(pty_master, &b, 1) != 1) { /* nobody reading: lost, as on a UART */ }
}

/* Host -> UART: keep the UART's input FIFO topped up from the pty (the UART paces delivery). */
static void feed_uart(void) {
  if (!uart0 || pty_master < 0) return;
  for (;;) {
    if (host_done == host_len) {
      ssize_t n = read(pty_master, host_buf, sizeof host_buf);
      if (n <= 0) return;
      host_len = (size_t)n;
      host_done = 0;
    }
    /* full as simavr's fifo_declare.h has it (its functions are not exported) */
    if (((uart0->input.write + 1) & (uart_fifo_fifo_size - 1)) == uart0->input.read) return;
    avr_raise_irq(uart_in, host_buf[host_done++]);
  }
}

/* Duty the drill sees on D6: OC0A's compare value when the PWM output is connected, else the pin. */
static int read_duty(void) {
  if (avr->data[REG_TCCR0A] & 0x80) return avr->data[REG_OCR0A];
  return (avr->data[REG_PORTD] & 0x40) ? 255 : 0;
}

static void print_stat(double wall) {
  printf("stat t=%.6f steps=%lu net=%ld pos=%ld first=%.6f last=%.6f en=%d en_fall=%.6f duty=%d "
         "duty_off=%.6f rx=%.6f nl=%.6f x18=%.6f hold=%.6f hold_steps=%lu press=%.6f tx=%.6f wdtcsr=%u wall=%.6f\n",
         sim_s((long long)avr->cycle), steps, net, start_steps + net, sim_s(first_step), sim_s(last_step),
         en_level, sim_s(en_fall), duty, sim_s(duty_off), sim_s(last_rx), sim_s(last_nl),
         sim_s(last_x18), sim_s(last_hold), hold_steps, sim_s(last_press), sim_s(last_tx), avr->data[REG_WDTCSR], wall);
  fflush(stdout);
}

static double wall_now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* After avr_reset the PIN registers are cleared but the IRQs still hold their old values and
 * filter an equal value out, so every input is driven to the other level and back. */
static void force_pin(avr_irq_t *irq, int level) {
  avr_raise_irq(irq, !level);
  avr_raise_irq(irq, level);
}

static void set_inputs_idle(void) {
  long phys = start_steps + net;
  min_level = phys <= 0;
  max_level = phys >= max_switch;
  declare_external();
  force_pin(pin_limit_min, min_level);
  force_pin(pin_limit_max, max_level);
  force_pin(pin_estop, estop_pressed);
  avr_raise_irq(adc0, 2500);          /* joystick centred */
}

/* A byte the firmware took from UDR0: its UART input FIFO's read cursor moved on. */
static void watch_uart_fifo(void) {
  if (!uart0 || uart0->input.read == rx_read) return;
  uint16_t b = uart0->input.buffer[rx_read & (uart_fifo_fifo_size - 1)];
  rx_read = uart0->input.read;
  if ((b & 0xFF) == 0x18) last_x18 = (long long)avr->cycle;
  if ((b & 0xFF) == '!') { last_hold = (long long)avr->cycle; hold_steps = steps; }
}

/* A new pty behind LINK (start-up, and `restore` after `cut`); 0 on success. */
static int open_link(void) {
  if (openpty(&pty_master, &pty_slave, pty_name, NULL, NULL) < 0) {
    fprintf(stderr, "cannot open a pty: %s\n", strerror(errno));
    return -1;
  }
  struct termios tio;
  tcgetattr(pty_slave, &tio);
  cfmakeraw(&tio);
  tcsetattr(pty_slave, TCSANOW, &tio);
  fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
  unlink(link_path);
  if (symlink(pty_name, link_path) != 0) {
    fprintf(stderr, "cannot link %s -> %s: %s\n", link_path, pty_name, strerror(errno));
    return -1;
  }
  return 0;
}

/* `cut`: the data link goes away while the MCU keeps running (its comm watchdog must act). */
static void cut_link(void) {
  if (pty_master >= 0) close(pty_master);
  if (pty_slave >= 0) close(pty_slave);
  pty_master = pty_slave = -1;
  host_len = host_done = 0;
  unlink(link_path);
}

static int handle_command(char *line, double wall) {
  int v;
  unsigned addr, byte;
  if (!strncmp(line, "stat", 4)) print_stat(wall);
  else if (sscanf(line, "poke %i %i", &addr, &byte) == 2) {
    if (addr < 0x100 || addr > avr->ramend) { printf("error address\n"); fflush(stdout); return 0; }
    avr->data[addr] = (uint8_t)byte;
    printf("ok\n"); fflush(stdout);
  }
  else if (sscanf(line, "estop %d", &v) == 1) {
    if (v && !estop_pressed) last_press = (long long)avr->cycle;
    estop_pressed = v != 0;
    declare_external();
    avr_raise_irq(pin_estop, estop_pressed);
    printf("ok\n"); fflush(stdout);
  } else if (sscanf(line, "adc %d", &v) == 1) {
    avr_raise_irq(adc0, (uint32_t)v);
    printf("ok\n"); fflush(stdout);
  } else if (!strncmp(line, "reset", 5)) {
    avr_reset(avr);
    if (uart0) rx_read = uart0->input.read;
    step_level = 0; en_level = 0;
    set_inputs_idle();
    printf("ok\n"); fflush(stdout);
  } else if (!strncmp(line, "cut", 3)) {
    cut_link();
    printf("ok\n"); fflush(stdout);
  } else if (!strncmp(line, "restore", 7)) {
    if (pty_master < 0 && open_link() != 0) { printf("error restore\n"); fflush(stdout); return 0; }
    printf("ok\n"); fflush(stdout);
  } else if (!strncmp(line, "clear", 5)) {
    steps = 0; first_step = last_step = en_fall = duty_off = -1;
    printf("ok\n"); fflush(stdout);
  } else if (!strncmp(line, "quit", 4)) return 1;
  else { printf("error unknown command\n"); fflush(stdout); }
  return 0;
}

int main(int argc, char **argv) {
  if (argc < 3) {
    fprintf(stderr, "usage: %s FIRMWARE.elf LINK [--free] [--start-steps N] [--max-switch N]\n", argv[0]);
    return 2;
  }
  int paced = 1;
  for (int i = 3; i < argc; ++i) {
    if (!strcmp(argv[i], "--free")) paced = 0;
    else if (!strcmp(argv[i], "--start-steps") && i + 1 < argc) start_steps = atol(argv[++i]);
    else if (!strcmp(argv[i], "--max-switch") && i + 1 < argc) max_switch = atol(argv[++i]);
    else { fprintf(stderr, "unknown argument %s\n", argv[i]); return 2; }
  }
  prctl(PR_SET_PDEATHSIG, SIGKILL);     /* never outlive the test that started us */

  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  if (elf_read_firmware(argv[1], &fw) != 0) { fprintf(stderr, "cannot read %s\n", argv[1]); return 1; }
  strcpy(fw.mmcu, "atmega328p");
  fw.frequency = F_CPU;
  avr = avr_make_mcu_by_name(fw.mmcu);
  if (!avr) { fprintf(stderr, "no atmega328p in simavr\n"); return 1; }
  avr_init(avr);
  avr_load_firmware(avr, &fw);
  avr->vcc = avr->avcc = avr->aref = 5000;
  /* simavr 1.6 re-polls INT0/INT1 every cycle while they are low; we use neither, keep it off. */
  avr_extint_set_strict_lvl_trig(avr, 0, 0);
  avr_extint_set_strict_lvl_trig(avr, 1, 0);

  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 4), step_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 5), dir_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0), en_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), rx_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), tx_hook, NULL);
  pin_limit_min = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 1);
  pin_limit_max = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 2);
  pin_estop = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 4);
  adc0 = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0);
  set_inputs_idle();

  for (avr_io_t *io = avr->io_port; io; io = io->next)
    if (io->kind && !strcmp(io->kind, "uart") && ((avr_uart_t *)io)->name == '0') uart0 = (avr_uart_t *)io;
  if (!uart0) { fprintf(stderr, "no uart0 in simavr\n"); return 1; }
  rx_read = uart0->input.read;
  uint32_t uart_flags = 0;             /* binary data: no copy of the output on our stdout */
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &uart_flags);
  uart_flags &= ~AVR_UART_FLAG_STDIO;
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &uart_flags);
  uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  link_path = argv[2];
  if (open_link() != 0) return 1;
  printf("pty %s\n", pty_name);
  fflush(stdout);

  fcntl(0, F_SETFL, fcntl(0, F_GETFL) | O_NONBLOCK);
  char cmd[256];
  size_t cmd_len = 0;
  double t0 = wall_now();
  uint64_t next_check = F_CPU / 1000;
  for (;;) {
    int st = avr_run(avr);
    if (st == cpu_Done || st == cpu_Crashed) {
      fprintf(stderr, "simavr stopped: state %d\n", st);
      unlink(argv[2]);
      _exit(1);
    }
    watch_uart_fifo();
    int d = read_duty();
    if (d == 0 && duty != 0) duty_off = (long long)avr->cycle;
    duty = d;
    if (avr->cycle < next_check) continue;
    next_check = avr->cycle + F_CPU / 1000;             /* every simulated millisecond */
    feed_uart();                /* 64 bytes of FIFO last 5.6 ms at 115200 baud: never starved */
    double wall = wall_now() - t0;
    if (paced) {
      double ahead = (double)avr->cycle / F_CPU - wall;
      if (ahead > 0.0005) {
        struct timespec ts = {0, (long)(ahead * 1e9)};
        nanosleep(&ts, NULL);
      } else if (ahead < -0.01) {
        /* We were descheduled: never race to catch up. Running faster than real time would
         * squeeze the host's heartbeats apart in simulated time and trip the watchdog. */
        t0 += -ahead - 0.01;
      }
    }
    for (;;) {
      char ch;
      ssize_t n = read(0, &ch, 1);
      if (n == 0) { unlink(argv[2]); _exit(0); }   /* parent gone */
      if (n < 0) break;
      if (ch == '\n') {
        cmd[cmd_len] = 0;
        cmd_len = 0;
        if (handle_command(cmd, wall)) { unlink(argv[2]); _exit(0); }
      } else if (cmd_len < sizeof cmd - 1) cmd[cmd_len++] = ch;
    }
  }
}
