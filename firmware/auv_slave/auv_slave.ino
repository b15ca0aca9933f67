/*
 * auv_slave.ino - the Arduino (ATmega328P, Uno/Nano) slave of the AUV.
 *
 * It reads the sensors, streams them to the master and drives the three motors; it has no
 * intelligence beyond the safety watchdogs. Wire protocol: docs/protocol.md, version 1
 * (code in firmware/src/protocol.c). Pin map and build options: firmware/README.md.
 *
 * Nothing in loop() waits on a sensor: sonar echoes are timed by a pin-change interrupt,
 * encoders count on interrupts, the ADC converts in the background, the IMU read is a
 * bounded I2C transfer (Wire timeout), serial output is written only when the TX buffer has
 * room for the whole frame.
 *
 * Compiled as C++ with `-include Arduino.h` by firmware/Makefile (no IDE): functions are
 * declared before use.
 */
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include <Wire.h>

#include "protocol.h"

/* ---- build options (firmware/Makefile passes -D...; defaults are the SPEC's) ---------- */
#ifndef SENSOR_PERIOD_MS
#define SENSOR_PERIOD_MS 20 /* SENSORS period, ms (50 Hz) */
#endif
#ifndef SOUND_SPEED_MPS
#define SOUND_SPEED_MPS 1480 /* speed of sound in water, m/s */
#endif
#ifndef SONAR_MAX_MM
#define SONAR_MAX_MM 5000 /* a range at or past this is "no echo" */
#endif
#ifndef SONAR_GAP_US
#define SONAR_GAP_US 2000 /* quiet time between two pings (reverberation dies out) */
#endif
#ifndef HOST_TIMEOUT_MS
#define HOST_TIMEOUT_MS 300 /* host silence that stops the motors (docs/protocol.md) */
#endif
#ifndef STATUS_PERIOD_MS
#define STATUS_PERIOD_MS 1000
#endif
#ifndef HELLO_REPEAT_MS
#define HELLO_REPEAT_MS 1000 /* HELLO again this often while the host is silent */
#endif
#ifndef SERIAL_BAUD
#define SERIAL_BAUD 115200
#endif
#if !defined(PRESSURE_ANALOG) && !defined(PRESSURE_MS5837)
#define PRESSURE_ANALOG 1
#endif

#define FW_NAME "auv-slave"
#define FW_MAJOR 1
#define FW_MINOR 0
#define FW_PATCH 0

/* Echo timeout: the round trip of the maximum range plus 1 ms for the module's lead. */
#define SONAR_TIMEOUT_US (2000UL * SONAR_MAX_MM / SOUND_SPEED_MPS + 1000UL)

/* ---- pin map (firmware/README.md) ---------------------------------------------------- */
static const uint8_t PWM_PIN[3] = {5, 6, 9};  /* thrust OC0B, steer OC0A, ballast OC1A */
static const uint8_t DIR_PIN[3] = {4, 7, 10}; /* high = negative (reverse) */
#define ENC_THRUST_PIN 2                      /* INT0 */
#define ENC_STEER_PIN 3                       /* INT1 */
#define ENC_BALLAST_BIT 2                     /* A2 = PC2, PCINT10 */
#define ECHO_BIT 0                            /* D8 = PB0, PCINT0: the echo multiplexer output */
#define SEL_SHIFT 3                           /* D11..D13 = PB3..PB5: multiplexer select */
#define TRIG_BIT 1                            /* A1 = PC1: trigger shared by all six sonars */
#define IMU_ADDR 0x68
#define MS5837_ADDR 0x76

/* ---- reset cause, captured before the C runtime clears anything ---------------------- */
static uint8_t mcusr_at_boot __attribute__((section(".noinit")));

/* Runs from .init3, before main(): keep MCUSR, and stop a watchdog left running by a
 * watchdog reset (it would otherwise fire again during start-up). */
extern "C" void early_init(void) __attribute__((naked, used, section(".init3")));
extern "C" void early_init(void)
{
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

/* ---- state shared with interrupts ---------------------------------------------------- */
static volatile int32_t enc_count[3];
static volatile int8_t enc_sign[3] = {1, 1, 1}; /* sign of the last non-zero command */
static volatile uint8_t echo_state;             /* 0 wait rise, 1 high, 2 done */
static volatile uint32_t echo_rise_us, echo_fall_us;

/* ---- main-loop state ----------------------------------------------------------------- */
static proto_rx_t rx;
static uint16_t sonar_mm[6];
static uint32_t sonar_t_ms[6];
static uint8_t sonar_valid_mask; /* bit k: sonar k has been measured at least once */
static uint8_t sonar_slot;
static uint8_t sonar_busy;
static uint32_t sonar_t_us; /* trigger time, or end of the last slot when idle */

static int16_t imu_accel[3], imu_gyro[3];
static uint8_t imu_ok;
static uint32_t imu_retry_ms;

static uint32_t pressure_reading;
static uint8_t pressure_ok;

static uint16_t sensors_seq;
static uint32_t next_sensors_ms;
static uint8_t sensors_pending;
static uint16_t loop_overruns;
static uint16_t rx_overruns;
static uint8_t overrun_since_status;

static uint32_t last_host_ms;
static uint8_t host_silent;
static uint16_t last_motor_seq;

static uint32_t last_status_ms;
static uint16_t last_status_flags;
static uint8_t status_pending;
static uint8_t reset_cause;

static uint32_t last_hello_ms;
static uint8_t hello_pending;

/* ---- declarations (no automatic prototypes: this is compiled as plain C++) ---------- */
static void enc_thrust_isr(void);
static void enc_steer_isr(void);
static void motors_apply(const int16_t pwm[3]);
static uint16_t flags_now(void);
static bool send_frame(const proto_frame_t *f);
static void sonar_step(uint32_t now_us, uint32_t now_ms);
static bool imu_init(void);
static void imu_read(uint32_t now_ms);
static void pressure_init(void);
static void pressure_step(uint32_t now_ms);
static void serial_step(uint32_t now_ms);
static void send_sensors(uint32_t now_ms);
static void send_status(uint32_t now_ms);
static void send_hello(uint32_t now_ms);
static void step(uint32_t now_ms, bool tick);

/* ---- interrupts ---------------------------------------------------------------------- */
static void enc_thrust_isr(void) { enc_count[0] += enc_sign[0]; }
static void enc_steer_isr(void) { enc_count[1] += enc_sign[1]; }

/* Port C pin change: the ballast encoder (rising edges counted). */
ISR(PCINT1_vect)
{
    static uint8_t last;
    uint8_t now = PINC & _BV(ENC_BALLAST_BIT);
    if (now && !last) enc_count[2] += enc_sign[2];
    last = now;
}

/* Port B pin change: the echo line of the selected sonar; its high time is the round trip. */
ISR(PCINT0_vect)
{
    uint32_t t = micros();
    if (PINB & _BV(ECHO_BIT)) {
        if (echo_state == 0) {
            echo_rise_us = t;
            echo_state = 1;
        }
    } else if (echo_state == 1) {
        echo_fall_us = t;
        echo_state = 2;
    }
}

/* ---- motors -------------------------------------------------------------------------- */
/* Set each motor: |pwm| clamped to 255 is the 8-bit duty, the sign drives the direction
 * pin (high = negative). The encoders are single-channel: they count with the sign of the
 * last non-zero command (a motor coasting after a stop keeps its sign). */
static void motors_apply(const int16_t pwm[3])
{
    for (uint8_t k = 0; k < 3; k++) {
        int16_t v = pwm[k];
        if (v > 255) v = 255;
        if (v < -255) v = -255;
        if (v != 0) enc_sign[k] = v < 0 ? -1 : 1; /* one byte: atomic */
        digitalWrite(DIR_PIN[k], v < 0 ? HIGH : LOW);
        analogWrite(PWM_PIN[k], v < 0 ? -v : v);
    }
}

static uint16_t flags_now(void)
{
    uint16_t f = 0;
    if (host_silent) f |= PROTO_FLAG_HOST_SILENT;
    if (!imu_ok) f |= PROTO_FLAG_IMU_FAULT;
    if (!pressure_ok) f |= PROTO_FLAG_PRESSURE_FAULT;
    if (overrun_since_status) f |= PROTO_FLAG_RX_OVERRUN;
    if (reset_cause & PROTO_RESET_WATCHDOG) f |= PROTO_FLAG_WDT_RESET;
    return f;
}

/* Write a whole frame if the TX buffer has room for it now; never blocks. */
static bool send_frame(const proto_frame_t *f)
{
    uint8_t wire[PROTO_MAX_ENCODED];
    size_t n = proto_encode(f, wire);
    if ((size_t)Serial.availableForWrite() < n) return false;
    Serial.write(wire, n);
    return true;
}

/* ---- sonars: one shared trigger, a multiplexer picks which echo reaches D8 ------------ */
static void sonar_step(uint32_t now_us, uint32_t now_ms)
{
    if (!sonar_busy) {
        if ((uint32_t)(now_us - sonar_t_us) < SONAR_GAP_US) return;
        echo_state = 0;
        PORTC |= _BV(TRIG_BIT); /* 10 us trigger pulse */
        delayMicroseconds(10);
        PORTC &= ~_BV(TRIG_BIT);
        sonar_t_us = micros();
        sonar_busy = 1;
        return;
    }
    uint8_t st = echo_state;
    uint16_t mm;
    if (st == 2) {
        uint32_t width;
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { width = echo_fall_us - echo_rise_us; }
        /* range = c * t / 2, t the round trip: mm = us * (m/s) / 2000 */
        uint32_t r = width * SOUND_SPEED_MPS / 2000UL;
        mm = r >= SONAR_MAX_MM ? 0xFFFF : (uint16_t)r;
    } else if ((uint32_t)(now_us - sonar_t_us) > SONAR_TIMEOUT_US) {
        mm = 0xFFFF; /* no echo, or an echo longer than the maximum range */
    } else {
        return;
    }
    sonar_mm[sonar_slot] = mm;
    sonar_t_ms[sonar_slot] = now_ms;
    sonar_valid_mask |= (uint8_t)(1u << sonar_slot);
    sonar_slot = (uint8_t)((sonar_slot + 1) % 6);
    /* select the next sonar now, so the multiplexer settles during the gap */
    PORTB = (uint8_t)((PORTB & ~(0x07 << SEL_SHIFT)) | (sonar_slot << SEL_SHIFT));
    sonar_busy = 0;
    sonar_t_us = micros();
}

/* ---- IMU: MPU-6050 at 0x68; bounded transfers, an absent IMU only raises a flag ------- */
static bool imu_write(uint8_t reg, uint8_t value)
{
    Wire.beginTransmission(IMU_ADDR);
    Wire.write(reg);
    Wire.write(value);
    return Wire.endTransmission() == 0;
}

static bool imu_init(void)
{
    /* wake up (PWR_MGMT_1 = 0), gyro +-250 deg/s, accel +-2 g */
    return imu_write(0x6B, 0x00) && imu_write(0x1B, 0x00) && imu_write(0x1C, 0x00);
}

static void imu_read(uint32_t now_ms)
{
    if (!imu_ok) {
        if ((uint32_t)(now_ms - imu_retry_ms) < 1000) return;
        imu_retry_ms = now_ms;
        if (!imu_init()) return;
    }
    uint8_t b[14];
    bool ok = false;
    Wire.beginTransmission(IMU_ADDR);
    Wire.write(0x3B); /* ACCEL_XOUT_H: accel x,y,z, temperature, gyro x,y,z (big-endian) */
    if (Wire.endTransmission() == 0 && Wire.requestFrom((uint8_t)IMU_ADDR, (uint8_t)14) == 14) {
        for (uint8_t i = 0; i < 14; i++) b[i] = (uint8_t)Wire.read();
        ok = true;
    }
    if (!ok) {
        imu_ok = 0;
        imu_retry_ms = now_ms;
        return;
    }
    imu_ok = 1;
    for (uint8_t k = 0; k < 3; k++) {
        imu_accel[k] = (int16_t)((b[2 * k] << 8) | b[2 * k + 1]);
        imu_gyro[k] = (int16_t)((b[8 + 2 * k] << 8) | b[8 + 2 * k + 1]);
    }
}

#if defined(PRESSURE_ANALOG)
/* ---- pressure, analog transducer on A0 ----------------------------------------------
 * One conversion per loop tick (~1 kHz, no ADC interrupt: it would wake the CPU ~10 k
 * times a second); 16 conversions summed and scaled by 4 give ADC counts x 64, a fresh
 * reading every ~16 ms. */
#define ADC_SAMPLES 16
static uint32_t adc_sum;
static uint8_t adc_n;

static void pressure_step(uint32_t now_ms);

static void pressure_init(void)
{
    ADMUX = _BV(REFS0); /* AVcc reference, channel 0 */
    ADCSRA |= _BV(ADSC);
    /* one full sum before HELLO (bounded: 16 conversions, ~1.7 ms), so the first frames
     * carry a reading instead of a spurious pressure fault */
    for (uint8_t i = 0; i < ADC_SAMPLES; i++) {
        while (ADCSRA & _BV(ADSC)) {
        }
        pressure_step(0);
    }
}

static void pressure_step(uint32_t now_ms)
{
    (void)now_ms;
    if (ADCSRA & _BV(ADSC)) return; /* conversion running */
    adc_sum += ADC;
    if (++adc_n == ADC_SAMPLES) {
        pressure_reading = adc_sum * (64 / ADC_SAMPLES);
        /* a reading at a rail means an open or shorted transducer */
        pressure_ok = adc_sum >= 2UL * ADC_SAMPLES && adc_sum <= 1021UL * ADC_SAMPLES;
        adc_sum = 0;
        adc_n = 0;
    }
    ADCSRA |= _BV(ADSC);
}
#else
/* ---- pressure, MS5837-30BA on I2C at 0x76: reading in Pa (first-order compensation) --- */
static uint16_t ms_c[7];
static uint8_t ms_phase; /* 0 not ready, 1 converting D1, 2 converting D2 */
static uint32_t ms_d1, ms_t_ms;

static bool ms_cmd(uint8_t c)
{
    Wire.beginTransmission(MS5837_ADDR);
    Wire.write(c);
    return Wire.endTransmission() == 0;
}

static bool ms_read(uint8_t cmd, uint8_t n, uint32_t *v)
{
    if (!ms_cmd(cmd) || Wire.requestFrom((uint8_t)MS5837_ADDR, n) != n) return false;
    uint32_t r = 0;
    for (uint8_t i = 0; i < n; i++) r = (r << 8) | (uint8_t)Wire.read();
    *v = r;
    return true;
}

static void pressure_init(void)
{
    pressure_ok = 0;
    ms_phase = 0;
    if (!ms_cmd(0x1E)) return; /* reset */
    delay(10);
    for (uint8_t i = 0; i < 7; i++) {
        uint32_t w;
        if (!ms_read((uint8_t)(0xA0 + 2 * i), 2, &w)) return;
        ms_c[i] = (uint16_t)w;
    }
    if (ms_cmd(0x4A)) { /* convert D1, OSR 8192 */
        ms_phase = 1;
        ms_t_ms = millis();
    }
}

static void pressure_step(uint32_t now_ms)
{
    if (ms_phase == 0) {
        if ((uint32_t)(now_ms - ms_t_ms) > 1000) {
            ms_t_ms = now_ms;
            pressure_init();
        }
        return;
    }
    if ((uint32_t)(now_ms - ms_t_ms) < 20) return; /* OSR 8192 takes up to 18 ms */
    uint32_t d;
    if (!ms_read(0x00, 3, &d)) {
        pressure_ok = 0;
        ms_phase = 0;
        return;
    }
    if (ms_phase == 1) {
        ms_d1 = d;
        ms_phase = ms_cmd(0x5A) ? 2 : 0; /* convert D2 */
    } else {
        int32_t dt = (int32_t)d - ((int32_t)ms_c[5] << 8);
        int64_t off = ((int64_t)ms_c[2] << 16) + (((int64_t)ms_c[4] * dt) >> 7);
        int64_t sens = ((int64_t)ms_c[1] << 15) + (((int64_t)ms_c[3] * dt) >> 8);
        int32_t p = (int32_t)(((((int64_t)ms_d1 * sens) >> 21) - off) >> 13); /* 0.1 mbar */
        pressure_reading = p > 0 ? (uint32_t)p * 10UL : 0; /* Pa */
        pressure_ok = 1;
        ms_phase = ms_cmd(0x4A) ? 1 : 0;
    }
    ms_t_ms = now_ms;
}
#endif

/* ---- serial input: MOTORS and HEARTBEAT ---------------------------------------------- */
static void serial_step(uint32_t now_ms)
{
    int avail = Serial.available();
    if (avail >= SERIAL_RX_BUFFER_SIZE - 1) {
        rx_overruns++; /* the buffer was full: bytes may have been lost */
        overrun_since_status = 1;
    }
    proto_frame_t f;
    while (avail-- > 0) {
        if (!proto_rx_feed(&rx, (uint8_t)Serial.read(), &f)) continue;
        if (f.type == PROTO_MOTORS) {
            motors_apply(f.u.motors.pwm);
            last_motor_seq = f.u.motors.seq;
            last_host_ms = now_ms;
            host_silent = 0;
        } else if (f.type == PROTO_HEARTBEAT) {
            last_host_ms = now_ms;
        }
    }
}

static void send_sensors(uint32_t now_ms)
{
    proto_frame_t f;
    proto_sensors_t *s = &f.u.sensors;
    f.type = PROTO_SENSORS;
    s->seq = sensors_seq;
    s->t_ms = now_ms;
    for (uint8_t k = 0; k < 6; k++) {
        if (sonar_valid_mask & (1u << k)) {
            uint32_t age = now_ms - sonar_t_ms[k];
            s->sonar_mm[k] = sonar_mm[k];
            s->sonar_age_ms[k] = age > 0xFFFF ? 0xFFFF : (uint16_t)age;
        } else {
            s->sonar_mm[k] = 0xFFFF;
            s->sonar_age_ms[k] = 0xFFFF;
        }
    }
    for (uint8_t k = 0; k < 3; k++) {
        s->accel[k] = imu_ok ? imu_accel[k] : 0;
        s->gyro[k] = imu_ok ? imu_gyro[k] : 0;
    }
    s->pressure = pressure_reading;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        for (uint8_t k = 0; k < 3; k++) s->encoders[k] = enc_count[k];
    }
    s->flags = flags_now();
    if (send_frame(&f)) {
        sensors_seq++;
        sensors_pending = 0;
    }
}

static void send_status(uint32_t now_ms)
{
    proto_frame_t f;
    proto_status_t *s = &f.u.status;
    f.type = PROTO_STATUS;
    s->t_ms = now_ms;
    s->flags = flags_now();
    s->crc_errors = rx.crc_errors;
    s->framing_errors = rx.framing_errors;
    s->rx_overruns = rx_overruns;
    s->loop_overruns = loop_overruns;
    s->last_motor_seq = last_motor_seq;
    s->reset_cause = reset_cause;
    s->frames_ok = rx.frames_ok;
    if (send_frame(&f)) {
        status_pending = 0;
        last_status_ms = now_ms;
        overrun_since_status = 0; /* reported: clear before noting the flags sent */
        last_status_flags = flags_now();
    }
}

/* HELLO: at boot, and every HELLO_REPEAT_MS while the host is silent (docs/protocol.md):
 * a host that opens the port late, without a reset, flushes the boot HELLO and then waits
 * for one before it sends anything. Written only when the TX buffer has room for it. */
static void send_hello(uint32_t now_ms)
{
    proto_frame_t f;
    memset(&f, 0, sizeof(f));
    f.type = PROTO_HELLO;
    memcpy(f.u.hello.name, FW_NAME, sizeof(FW_NAME) - 1);
    f.u.hello.major = FW_MAJOR;
    f.u.hello.minor = FW_MINOR;
    f.u.hello.patch = FW_PATCH;
    f.u.hello.reset_cause = reset_cause;
    f.u.hello.sensor_period_ms = SENSOR_PERIOD_MS;
    f.u.hello.watchdog_ms = HOST_TIMEOUT_MS;
    if (send_frame(&f)) {
        hello_pending = 0;
        last_hello_ms = now_ms;
    }
}

void setup(void)
{
    reset_cause = mcusr_at_boot & 0x0F;
    static const int16_t zero[3] = {0, 0, 0};
    for (uint8_t k = 0; k < 3; k++) {
        pinMode(DIR_PIN[k], OUTPUT);
        pinMode(PWM_PIN[k], OUTPUT);
    }
    motors_apply(zero);
    enc_sign[0] = enc_sign[1] = enc_sign[2] = 1;

    DDRB |= (uint8_t)(0x07 << SEL_SHIFT); /* multiplexer select, sonar 0 first */
    PORTB &= (uint8_t)~(0x07 << SEL_SHIFT);
    DDRB &= (uint8_t)~_BV(ECHO_BIT);
    DDRC |= _BV(TRIG_BIT);
    PORTC &= (uint8_t)~_BV(TRIG_BIT);
    DDRC &= (uint8_t)~_BV(ENC_BALLAST_BIT);
    for (uint8_t k = 0; k < 6; k++) sonar_mm[k] = 0xFFFF;

    pinMode(ENC_THRUST_PIN, INPUT);
    pinMode(ENC_STEER_PIN, INPUT);
    attachInterrupt(digitalPinToInterrupt(ENC_THRUST_PIN), enc_thrust_isr, RISING);
    attachInterrupt(digitalPinToInterrupt(ENC_STEER_PIN), enc_steer_isr, RISING);
    PCMSK0 = _BV(PCINT0);  /* D8: echo */
    PCMSK1 = _BV(PCINT10); /* A2: ballast encoder */
    PCIFR = _BV(PCIF0) | _BV(PCIF1);
    PCICR |= _BV(PCIE0) | _BV(PCIE1);

    proto_rx_init(&rx);
    Serial.begin(SERIAL_BAUD); /* the receiver is enabled from here on */

    Wire.begin();
    Wire.setClock(400000);
    Wire.setWireTimeout(3000, true); /* a stuck bus costs at most 3 ms, then resets TWI */
    imu_ok = imu_init();
    pressure_init();

    wdt_enable(WDTO_500MS);

    uint32_t now = millis();
    hello_pending = 1;
    send_hello(now); /* the TX buffer is empty: this fits */

    last_host_ms = now;
    next_sensors_ms = now + SENSOR_PERIOD_MS;
    last_status_ms = now;
    status_pending = 1;
    sonar_t_us = micros();
}

/* One pass of the main loop's work; tick = a new millisecond began. */
static void step(uint32_t now_ms, bool tick)
{
    serial_step(now_ms);
    sonar_step(micros(), now_ms);
    if (tick) pressure_step(now_ms);

    if (!host_silent && (uint32_t)(now_ms - last_host_ms) > HOST_TIMEOUT_MS) {
        static const int16_t zero[3] = {0, 0, 0};
        motors_apply(zero);
        host_silent = 1; /* the flag change sends STATUS below, at once */
        hello_pending = 1; /* and a HELLO: the host may be gone and come back late */
    }
    if (host_silent && (uint32_t)(now_ms - last_hello_ms) >= HELLO_REPEAT_MS) hello_pending = 1;
    if (hello_pending) send_hello(now_ms);

    if ((int32_t)(now_ms - next_sensors_ms) >= 0) {
        if (sensors_pending) loop_overruns++; /* the previous frame never left */
        next_sensors_ms += SENSOR_PERIOD_MS;
        if ((int32_t)(now_ms - next_sensors_ms) >= 0) {
            loop_overruns++; /* the loop fell a whole period behind: resynchronise */
            next_sensors_ms = now_ms + SENSOR_PERIOD_MS;
        }
        imu_read(now_ms);
        sensors_pending = 1;
    }
    if (sensors_pending) send_sensors(now_ms);

    if (flags_now() != last_status_flags ||
        (uint32_t)(now_ms - last_status_ms) >= STATUS_PERIOD_MS)
        status_pending = 1;
    if (status_pending) send_status(now_ms);
}

void loop(void)
{
    static uint32_t last_tick_ms;
    wdt_reset();
    uint32_t now_ms = millis();
    /* Woken by an interrupt with nothing to do (a TX byte left, an encoder edge): sleep
     * again at once. Time-based work runs once per millisecond tick. */
    bool tick = now_ms != last_tick_ms;
    if (tick || Serial.available() || echo_state == 2 || sensors_pending || status_pending ||
        hello_pending) {
        last_tick_ms = now_ms;
        step(now_ms, tick);
    }

    /* Idle until the next interrupt: timer0 (every 1.024 ms), a received byte, an echo or
     * encoder edge, TWI or the UART's TX. The loop therefore runs at least every 1.024 ms;
     * an interrupt landing just before the sleep costs at most that much. */
    set_sleep_mode(SLEEP_MODE_IDLE);
    sleep_enable();
    sleep_cpu();
    sleep_disable();
}
