/*
 * harness.c - firmware-in-the-loop: runs the unmodified firmware ELF in simavr, bridges
 * UART0 to a pseudo-terminal and drives the sensor pins from outside.
 *
 *   harness [--unthrottled] [--no-wait] [--sound-speed M_PER_S] firmware.elf
 *
 * First stdout line: the pty slave path (open it at 115200 8N1 like the real Arduino).
 * By default the AVR is held in reset until a client first opens that path (a real Uno
 * resets on port open), so the HELLO frame is never lost; --no-wait starts at once.
 * Runs throttled to wall clock (16 M cycles per second) unless --unthrottled.
 *
 * Line protocol on stdin (firmware/README.md):
 *   sonar F B L R D U        ranges in mm; 0 or >= 65535 = no echo
 *   imu AX AY AZ GX GY GZ    raw MPU-6050 registers (int16); "imu off" / "imu on"
 *   pressure ADC             ADC counts 0..1023 on A0 (AVCC = 5 V)
 *   enc R1 R2 R3             encoder pulse rates, pulses/s (|R| is used: single-channel
 *                            encoders, the firmware takes the sign from the DIR pin)
 *   time                     -> "time <sim_us> <wall_us>"
 *   hang                     fault injection: the instruction at the AVR's program counter
 *                            becomes a jump to itself (rjmp .-2) until the next reset, as
 *                            a stuck loop in the firmware would; -> "hang <T_US> <pc>"
 *   quit
 * stdout, on every change of a motor output (polled every 1000 cycles = 62.5 us):
 *   pwm D1 DIR1 D2 DIR2 D3 DIR3 T_US    (duty 0..255, dir 1 = negative, simulated time)
 * and on every reset of the AVR after the first (the watchdog's, for one):
 *   reset MCUSR T_US                    (MCUSR as the reset left it: bit 3 WDRF = watchdog)
 *
 * Single-threaded: one loop runs the core in 1 ms slices and services the pty and stdin
 * between slices.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_adc.h"
#include "avr_extint.h"
#include "avr_ioport.h"
#include "avr_twi.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"

#define FREQ 16000000UL
#define SLICE_CYCLES (FREQ / 1000)
#define PWM_POLL_CYCLES 1000
#define ECHO_LEAD_US 100 /* time from the trigger's falling edge to the echo's rise */
#define IMU_ADDR 0x68

/* data-space addresses of the ATmega328P registers the harness reads back */
#define R_PORTB 0x25
#define R_PORTD 0x2B
#define R_TCCR0A 0x44
#define R_OCR0A 0x47
#define R_OCR0B 0x48
#define R_TCCR1A 0x80
#define R_OCR1AL 0x88
#define R_MCUSR 0x54

static avr_t *avr;
static uint64_t run_steps; /* avr_run calls: instructions + sleep chunks */
static double sound_speed = 1480.0;

/* ---- UART <-> pty ------------------------------------------------------------------- */
static int pty_fd = -1;
static int pty_open;   /* a client has the slave open (no POLLHUP) */
static uint8_t in_q[8192];
static size_t in_head, in_len;
static uint8_t out_q[65536];
static size_t out_len;
static int uart_xon = 1;
static avr_irq_t *uart_in_irq;

static void uart_feed(void)
{
    while (uart_xon && in_len) {
        uint8_t b = in_q[in_head];
        in_head = (in_head + 1) % sizeof(in_q);
        in_len--;
        avr_raise_irq(uart_in_irq, b);
    }
}

static void uart_out_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (out_len < sizeof(out_q)) out_q[out_len++] = (uint8_t)value;
}

static void uart_xon_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 1;
    uart_feed();
}

static void uart_xoff_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 0;
}

/* ---- sonars: shared trigger on PC1, multiplexer select PB3..5, echo on PB0 ---------- */
static uint32_t sonar_mm[6] = {65535, 65535, 65535, 65535, 65535, 65535};
static avr_irq_t *echo_irq;
static uint32_t trig_last;
static avr_cycle_count_t echo_fall_at;

static avr_cycle_count_t echo_fall_cb(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)when;
    (void)param;
    avr_raise_irq(echo_irq, 0);
    return 0;
}

static avr_cycle_count_t echo_rise_cb(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)param;
    avr_raise_irq(echo_irq, 1);
    avr_cycle_timer_register(a, echo_fall_at - when, echo_fall_cb, NULL);
    return 0;
}

static void trig_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    value &= 1;
    if (trig_last && !value) {
        unsigned k = (avr->data[R_PORTB] >> 3) & 7;
        avr_cycle_timer_cancel(avr, echo_rise_cb, NULL);
        avr_cycle_timer_cancel(avr, echo_fall_cb, NULL);
        avr_raise_irq(echo_irq, 0);
        if (k < 6 && sonar_mm[k] > 0 && sonar_mm[k] < 65535) {
            /* echo high for the round trip 2 r / c */
            double width_s = 2.0 * sonar_mm[k] / 1000.0 / sound_speed;
            avr_cycle_count_t lead = (avr_cycle_count_t)(ECHO_LEAD_US * (FREQ / 1000000));
            echo_fall_at = avr->cycle + lead + (avr_cycle_count_t)llround(width_s * FREQ);
            avr_cycle_timer_register(avr, lead, echo_rise_cb, NULL);
        }
    }
    trig_last = value;
}

/* ---- IMU: a register-style I2C device at 0x68 (MPU-6050 layout) --------------------- */
static uint8_t imu_regs[128];
static uint8_t imu_ptr;
static int imu_present = 1;
static int imu_selected;
static int imu_expect_reg;
static avr_irq_t *twi_in_irq;

static void imu_set(const int v[6])
{
    for (int k = 0; k < 3; k++) {
        imu_regs[0x3B + 2 * k] = (uint8_t)((v[k] >> 8) & 0xFF);
        imu_regs[0x3C + 2 * k] = (uint8_t)(v[k] & 0xFF);
        imu_regs[0x43 + 2 * k] = (uint8_t)((v[3 + k] >> 8) & 0xFF);
        imu_regs[0x44 + 2 * k] = (uint8_t)(v[3 + k] & 0xFF);
    }
}

static void twi_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    avr_twi_msg_irq_t v;
    v.u.v = value;
    if (v.u.twi.msg & TWI_COND_STOP) imu_selected = 0; /* the pointer is kept */
    if (v.u.twi.msg & TWI_COND_START) {
        imu_selected = 0;
        if (imu_present && (v.u.twi.addr >> 1) == IMU_ADDR) {
            imu_selected = 1;
            imu_expect_reg = !(v.u.twi.addr & 1);
            avr_raise_irq(twi_in_irq, avr_twi_irq_msg(TWI_COND_ACK, v.u.twi.addr, 1));
        }
    }
    if (!imu_selected) return;
    if (v.u.twi.msg & TWI_COND_WRITE) {
        avr_raise_irq(twi_in_irq, avr_twi_irq_msg(TWI_COND_ACK, v.u.twi.addr, 1));
        if (imu_expect_reg) {
            imu_ptr = v.u.twi.data & 0x7F;
            imu_expect_reg = 0;
        } else {
            if (imu_ptr < 0x3B || imu_ptr > 0x48) imu_regs[imu_ptr] = v.u.twi.data;
            imu_ptr = (imu_ptr + 1) & 0x7F;
        }
    }
    if (v.u.twi.msg & TWI_COND_READ) {
        avr_raise_irq(twi_in_irq, avr_twi_irq_msg(TWI_COND_READ, v.u.twi.addr, imu_regs[imu_ptr]));
        imu_ptr = (imu_ptr + 1) & 0x7F;
    }
}

/* ---- encoders: pulse trains on PD2, PD3, PC2 ---------------------------------------- */
typedef struct {
    avr_irq_t *irq;
    double half_period; /* cycles */
    double next;        /* absolute cycle of the next edge */
    int level;
} enc_t;
static enc_t enc[3];

static avr_cycle_count_t enc_cb(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)when;
    enc_t *e = (enc_t *)param;
    e->level = !e->level;
    avr_raise_irq(e->irq, (uint32_t)e->level);
    e->next += e->half_period;
    return (avr_cycle_count_t)e->next;
}

static void enc_set(int k, double rate)
{
    enc_t *e = &enc[k];
    avr_cycle_timer_cancel(avr, enc_cb, e);
    rate = fabs(rate);
    if (rate < 1e-3) return;
    e->half_period = (double)FREQ / rate / 2.0;
    if (e->half_period < 50) e->half_period = 50; /* ~160 k pulses/s: beyond any encoder */
    e->next = (double)avr->cycle + e->half_period;
    avr_cycle_timer_register(avr, (avr_cycle_count_t)e->half_period, enc_cb, e);
}

/* ---- motor outputs read back from the timer and port registers ---------------------- */
static int pwm_last[6] = {-1, -1, -1, -1, -1, -1};

static avr_cycle_count_t pwm_poll_cb(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)param;
    uint8_t *d = a->data;
    int v[6];
    v[0] = (d[R_TCCR0A] & 0x20) ? d[R_OCR0B] : ((d[R_PORTD] >> 5) & 1) * 255; /* D5 OC0B */
    v[1] = (d[R_PORTD] >> 4) & 1;                                             /* D4 */
    v[2] = (d[R_TCCR0A] & 0x80) ? d[R_OCR0A] : ((d[R_PORTD] >> 6) & 1) * 255; /* D6 OC0A */
    v[3] = (d[R_PORTD] >> 7) & 1;                                             /* D7 */
    v[4] = (d[R_TCCR1A] & 0x80) ? d[R_OCR1AL] : ((d[R_PORTB] >> 1) & 1) * 255; /* D9 OC1A */
    v[5] = (d[R_PORTB] >> 2) & 1;                                              /* D10 */
    if (memcmp(v, pwm_last, sizeof(v)) != 0) {
        memcpy(pwm_last, v, sizeof(v));
        printf("pwm %d %d %d %d %d %d %llu\n", v[0], v[1], v[2], v[3], v[4], v[5],
               (unsigned long long)(when / (FREQ / 1000000)));
        fflush(stdout);
    }
    return when + PWM_POLL_CYCLES;
}

/* The firmware idles in SLEEP_MODE_IDLE between interrupts; simavr's default sleep
 * callback would usleep() for the skipped time. The harness keeps time itself. */
static void no_sleep(avr_t *a, avr_cycle_count_t how_long)
{
    (void)a;
    (void)how_long;
}

/* ---- time --------------------------------------------------------------------------- */
static uint64_t wall_us(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u;
}

/* ---- resets and the "hang" fault ------------------------------------------------------ */
static int hang_active;
static avr_flashaddr_t hang_pc;
static uint8_t hang_saved[2];
static int started; /* set once the run loop starts: resets before it are not reported */

/* MCUSR one cycle after a reset: every module's reset has run by then (the watchdog's sets
 * WDRF), and the firmware has not yet reached its .init3 code, which clears MCUSR. */
static avr_cycle_count_t reset_report_cb(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)when;
    (void)param;
    printf("reset %u %llu\n", (unsigned)a->data[R_MCUSR],
           (unsigned long long)(a->cycle / (FREQ / 1000000)));
    fflush(stdout);
    return 0;
}

/* An io module's reset, called by avr_reset() (which first cancels every cycle timer: the
 * PWM poll is registered again, and an echo pulse whose fall was pending ends here): undo
 * a "hang" and report the reset. */
static void harness_reset(avr_io_t *io)
{
    (void)io;
    if (hang_active) {
        avr->flash[hang_pc] = hang_saved[0];
        avr->flash[hang_pc + 1] = hang_saved[1];
        hang_active = 0;
    }
    if (started) {
        avr_raise_irq(echo_irq, 0);
        avr_cycle_timer_register(avr, PWM_POLL_CYCLES, pwm_poll_cb, NULL);
        avr_cycle_timer_register(avr, 1, reset_report_cb, NULL);
    }
}

static avr_io_t harness_io = {.kind = "harness", .reset = harness_reset};

static void hang(void)
{
    if (!hang_active) {
        hang_pc = avr->pc;
        hang_saved[0] = avr->flash[hang_pc];
        hang_saved[1] = avr->flash[hang_pc + 1];
        avr->flash[hang_pc] = 0xFF; /* rjmp .-2 = 0xCFFF, little-endian */
        avr->flash[hang_pc + 1] = 0xCF;
        hang_active = 1;
    }
    printf("hang %llu %u\n", (unsigned long long)(avr->cycle / (FREQ / 1000000)),
           (unsigned)hang_pc);
    fflush(stdout);
}

/* ---- commands ----------------------------------------------------------------------- */
static char cmd_buf[4096];
static size_t cmd_len;
static uint64_t wall_start;

static void command(char *line)
{
    char *tok = strtok(line, " \t\r\n");
    if (!tok) return;
    if (strcmp(tok, "sonar") == 0) {
        for (int k = 0; k < 6; k++) {
            char *t = strtok(NULL, " \t\r\n");
            if (t) sonar_mm[k] = (uint32_t)strtoul(t, NULL, 0);
        }
    } else if (strcmp(tok, "imu") == 0) {
        char *t = strtok(NULL, " \t\r\n");
        if (t && strcmp(t, "off") == 0) {
            imu_present = 0;
        } else if (t && strcmp(t, "on") == 0) {
            imu_present = 1;
        } else {
            int v[6] = {0};
            for (int k = 0; k < 6 && t; k++) {
                v[k] = (int)strtol(t, NULL, 0);
                t = strtok(NULL, " \t\r\n");
            }
            imu_set(v);
        }
    } else if (strcmp(tok, "pressure") == 0) {
        char *t = strtok(NULL, " \t\r\n");
        long adc = t ? strtol(t, NULL, 0) : 0;
        if (adc < 0) adc = 0;
        if (adc > 1023) adc = 1023;
        /* simavr converts mV * 1023 / AVCC, rounding down: the smallest mV for this count */
        uint32_t mv = (uint32_t)((adc * 5000 + 1022) / 1023);
        avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0), mv);
    } else if (strcmp(tok, "enc") == 0) {
        for (int k = 0; k < 3; k++) {
            char *t = strtok(NULL, " \t\r\n");
            if (t) enc_set(k, strtod(t, NULL));
        }
    } else if (strcmp(tok, "time") == 0) {
        printf("time %llu %llu %llu\n", (unsigned long long)(avr->cycle / (FREQ / 1000000)),
               (unsigned long long)(wall_us() - wall_start), (unsigned long long)run_steps);
        fflush(stdout);
    } else if (strcmp(tok, "hang") == 0) {
        hang();
    } else if (strcmp(tok, "quit") == 0) {
        exit(0);
    } else {
        printf("error unknown command %s\n", tok);
        fflush(stdout);
    }
}

static void read_stdin(void)
{
    char buf[1024];
    ssize_t n = read(0, buf, sizeof(buf));
    if (n <= 0) exit(0); /* the controlling process went away */
    for (ssize_t i = 0; i < n; i++) {
        if (buf[i] == '\n') {
            cmd_buf[cmd_len] = 0;
            command(cmd_buf);
            cmd_len = 0;
        } else if (cmd_len < sizeof(cmd_buf) - 1) {
            cmd_buf[cmd_len++] = buf[i];
        }
    }
}

static void service_pty(short revents)
{
    pty_open = !(revents & POLLHUP);
    if (revents & POLLIN) {
        uint8_t buf[512];
        ssize_t n = read(pty_fd, buf, sizeof(buf));
        for (ssize_t i = 0; i < n && in_len < sizeof(in_q); i++) {
            in_q[(in_head + in_len) % sizeof(in_q)] = buf[i];
            in_len++;
        }
    }
    if (out_len) {
        if (pty_open) {
            ssize_t n = write(pty_fd, out_q, out_len);
            if (n > 0) {
                memmove(out_q, out_q + n, out_len - (size_t)n);
                out_len -= (size_t)n;
            } else if (n < 0 && errno != EAGAIN) {
                out_len = 0;
            }
        } else {
            out_len = 0; /* nobody listening: the bytes are gone, as on a real line */
        }
    }
}

static int open_pty(char *path, size_t cap)
{
    int fd = posix_openpt(O_RDWR | O_NOCTTY);
    if (fd < 0 || grantpt(fd) || unlockpt(fd)) return -1;
    if (ptsname_r(fd, path, cap)) return -1;
    int s = open(path, O_RDWR | O_NOCTTY);
    if (s >= 0) {
        struct termios t;
        if (tcgetattr(s, &t) == 0) {
            cfmakeraw(&t);
            cfsetispeed(&t, B115200);
            cfsetospeed(&t, B115200);
            tcsetattr(s, TCSANOW, &t);
        }
        close(s);
    }
    fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
    return fd;
}

int main(int argc, char **argv)
{
    int throttled = 1, wait_open = 1;
    const char *elf = NULL;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--unthrottled") == 0) throttled = 0;
        else if (strcmp(argv[i], "--no-wait") == 0) wait_open = 0;
        else if (strcmp(argv[i], "--sound-speed") == 0 && i + 1 < argc)
            sound_speed = atof(argv[++i]);
        else elf = argv[i];
    }
    if (!elf || sound_speed <= 0) {
        fprintf(stderr, "usage: %s [--unthrottled] [--no-wait] [--sound-speed M_S] firmware.elf\n",
                argv[0]);
        return 2;
    }
    signal(SIGPIPE, SIG_IGN);

    /* simavr logs to stdout while loading: keep stdout for the line protocol */
    fflush(stdout);
    int saved_stdout = dup(1);
    dup2(2, 1);
    elf_firmware_t fw;
    memset(&fw, 0, sizeof(fw));
    if (elf_read_firmware(elf, &fw)) {
        fprintf(stderr, "harness: cannot read %s\n", elf);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) return 1;
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->frequency = FREQ;
    avr->vcc = avr->avcc = avr->aref = 5000;
    avr->log = 0;
    avr->sleep = no_sleep;
    avr_register_io(avr, &harness_io);
    fflush(stdout);
    dup2(saved_stdout, 1);
    close(saved_stdout);

    /* UART0: no sleeping on status polls, no console echo */
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_POLL_SLEEP | AVR_UART_FLAG_STDIO);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            uart_out_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            uart_xon_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff_hook, NULL);

    echo_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 1), trig_hook, NULL);

    twi_in_irq = avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT),
                            twi_hook, NULL);
    imu_regs[0x75] = IMU_ADDR; /* WHO_AM_I */
    imu_regs[0x6B] = 0x40;     /* PWR_MGMT_1 at power-up: sleeping */

    enc[0].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 2);
    enc[1].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 3);
    enc[2].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 2);
    /* simavr polls a low INT0/INT1 pin every cycle while ISC selects "low level" (the
     * reset value): with the encoder lines low that alone made the core ~5x slower. The
     * firmware uses rising edges; turn the strict level emulation off. */
    avr_extint_set_strict_lvl_trig(avr, 0, 0);
    avr_extint_set_strict_lvl_trig(avr, 1, 0);
    avr_raise_irq(echo_irq, 0);

    char path[256];
    pty_fd = open_pty(path, sizeof(path));
    if (pty_fd < 0) {
        perror("harness: pty");
        return 1;
    }
    printf("%s\n", path);
    fflush(stdout);

    /* Hold the AVR in reset until a client opens the port (as a Uno resets on open). */
    while (wait_open) {
        struct pollfd p[2] = {{pty_fd, POLLIN, 0}, {0, POLLIN, 0}};
        struct timespec ts = {0, 2000000};
        ppoll(p, 2, &ts, NULL);
        if (p[1].revents & (POLLIN | POLLHUP)) read_stdin();
        if (!(p[0].revents & POLLHUP)) break;
    }
    pty_open = 1;
    avr_cycle_timer_register(avr, PWM_POLL_CYCLES, pwm_poll_cb, NULL);
    started = 1;

    wall_start = wall_us();
    avr_cycle_count_t start_cycle = avr->cycle;
    for (;;) {
        avr_cycle_count_t target = avr->cycle + SLICE_CYCLES;
        while (avr->cycle < target) {
            int st = avr_run(avr);
            run_steps++;
            if (st == cpu_Done || st == cpu_Crashed) {
                fprintf(stderr, "harness: core stopped (state %d) at cycle %llu\n", st,
                        (unsigned long long)avr->cycle);
                return 3;
            }
        }
        uart_feed();
        /* wait for wall clock if ahead (throttled), servicing I/O meanwhile */
        for (;;) {
            int64_t ahead_us = 0;
            if (throttled) {
                uint64_t sim_us = (avr->cycle - start_cycle) / (FREQ / 1000000);
                ahead_us = (int64_t)sim_us - (int64_t)(wall_us() - wall_start);
            }
            struct pollfd p[2] = {{pty_fd, POLLIN, 0}, {0, POLLIN, 0}};
            /* a hung-up pty polls ready at once: then only watch stdin */
            int np = pty_open ? 2 : 1;
            struct pollfd *pp = pty_open ? p : p + 1;
            if (ahead_us > 100000) ahead_us = 100000;
            struct timespec ts = {0, ahead_us > 0 ? (long)ahead_us * 1000 : 0};
            ppoll(pp, (nfds_t)np, &ts, NULL);
            if (!pty_open) {
                struct pollfd q = {pty_fd, POLLIN, 0};
                poll(&q, 1, 0);
                p[0].revents = q.revents;
            }
            service_pty(p[0].revents);
            if (p[1].revents & (POLLIN | POLLHUP)) read_stdin();
            uart_feed();
            if (ahead_us <= 0 || !throttled) break;
            if (p[0].revents == 0 && p[1].revents == 0) break; /* slept the whole wait */
        }
    }
}
