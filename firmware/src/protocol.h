/*
 * protocol.h - wire protocol v1 between the master (bridge) and the Arduino.
 *
 * Plain C99, no I/O, no globals: the same file compiles for the ATmega328P firmware and for
 * the host test program (firmware/host/proto_host.c). The specification is docs/protocol.md:
 * each frame is COBS(body) 0x00; body = version(1) type(1) payload(n) crc16(2, little-endian),
 * CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0) over version..payload.
 * Every multi-byte payload field is little-endian.
 */
#ifndef AUV_PROTOCOL_H
#define AUV_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define PROTO_VERSION 1

enum proto_type {
    PROTO_HELLO = 0x01,     /* device -> host, once at boot */
    PROTO_SENSORS = 0x02,   /* device -> host, every SENSORS period */
    PROTO_MOTORS = 0x03,    /* host -> device */
    PROTO_HEARTBEAT = 0x04, /* host -> device */
    PROTO_STATUS = 0x05     /* device -> host, every 1 s and on flag change */
};

/* Payload lengths in bytes (docs/protocol.md, "Frame types"). */
#define PROTO_LEN_HELLO 24
#define PROTO_LEN_SENSORS 60
#define PROTO_LEN_MOTORS 10
#define PROTO_LEN_HEARTBEAT 2
#define PROTO_LEN_STATUS 19

/* Body = 2 header bytes + payload + 2 CRC bytes; the largest is SENSORS (64). */
#define PROTO_MAX_BODY (2 + PROTO_LEN_SENSORS + 2)
/* Longest run of bytes between delimiters a receiver keeps; longer is a framing error. */
#define PROTO_MAX_WIRE 80
/* Worst-case COBS-encoded frame including the 0x00 delimiter. */
#define PROTO_MAX_ENCODED (PROTO_MAX_BODY + PROTO_MAX_BODY / 254 + 2)

/* Status flag bits (u16), in SENSORS and STATUS. */
#define PROTO_FLAG_HOST_SILENT (1u << 0) /* motors forced to zero until a fresh MOTORS */
#define PROTO_FLAG_IMU_FAULT (1u << 1)   /* no answer from the IMU on I2C */
#define PROTO_FLAG_PRESSURE_FAULT (1u << 2)
#define PROTO_FLAG_RX_OVERRUN (1u << 3) /* serial receive overrun since the last STATUS */
#define PROTO_FLAG_WDT_RESET (1u << 4)  /* the last reset was by the hardware watchdog */
#define PROTO_FLAG_SIMULATED (1u << 5)  /* set by the simulated robot, never by firmware */

/* Reset-cause bits, as the AVR's MCUSR. */
#define PROTO_RESET_POWER_ON 1u
#define PROTO_RESET_EXTERNAL 2u
#define PROTO_RESET_BROWN_OUT 4u
#define PROTO_RESET_WATCHDOG 8u

typedef struct {
    char name[16]; /* ASCII, NUL-padded, not necessarily NUL-terminated */
    uint8_t major, minor, patch;
    uint8_t reset_cause;
    uint16_t sensor_period_ms;
    uint16_t watchdog_ms; /* host-silence timeout, ms */
} proto_hello_t;

typedef struct {
    uint16_t seq;
    uint32_t t_ms;
    uint16_t sonar_mm[6];     /* F, B, L, R, D, U; 0xFFFF = no echo */
    uint16_t sonar_age_ms[6]; /* saturates at 0xFFFF */
    int16_t accel[3];         /* raw LSB, 16384 LSB/g at +-2 g */
    int16_t gyro[3];          /* raw LSB, 131 LSB per deg/s at +-250 deg/s */
    uint32_t pressure;        /* ADC counts x 64 (analog) or Pa (MS5837) */
    int32_t encoders[3];      /* thrust, steer, ballast: accumulated signed counts */
    uint16_t flags;
} proto_sensors_t;

typedef struct {
    uint16_t seq;
    uint16_t ref_seq;
    int16_t pwm[3]; /* -255..255, sign = direction; the device clamps */
} proto_motors_t;

typedef struct {
    uint16_t seq;
} proto_heartbeat_t;

typedef struct {
    uint32_t t_ms;
    uint16_t flags;
    uint16_t crc_errors;
    uint16_t framing_errors;
    uint16_t rx_overruns;
    uint16_t loop_overruns;
    uint16_t last_motor_seq;
    uint8_t reset_cause;
    uint16_t frames_ok;
} proto_status_t;

typedef struct {
    uint8_t type; /* enum proto_type */
    union {
        proto_hello_t hello;
        proto_sensors_t sensors;
        proto_motors_t motors;
        proto_heartbeat_t heartbeat;
        proto_status_t status;
    } u;
} proto_frame_t;

/* Outcome of decoding one body. */
enum proto_result {
    PROTO_OK = 0,
    PROTO_ERR_CRC = 1,    /* counted as a CRC error */
    PROTO_ERR_FRAMING = 2 /* bad COBS, length, version or type: a framing error */
};

/* CRC-16/CCITT-FALSE over n bytes; crc16("123456789") == 0x29B1. */
uint16_t proto_crc16(const uint8_t *data, size_t n);

/* COBS-encode n bytes into out (room for n + n/254 + 1 bytes); returns the encoded length.
 * The 0x00 delimiter is not written. */
size_t proto_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);

/* COBS-decode n bytes (no delimiter) into out (cap bytes); returns the decoded length, or
 * -1 if the input is not valid COBS (a zero byte, a code past the end) or out is too small. */
int proto_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

/* Payload length of a frame type, or 0 for an unknown type. */
size_t proto_payload_len(uint8_t type);

/* Serialise a frame into its body (version, type, payload, CRC); returns the body length,
 * or 0 for an unknown type. body needs PROTO_MAX_BODY bytes. */
size_t proto_pack(const proto_frame_t *frame, uint8_t *body);

/* Serialise a frame onto the wire: COBS(body) 0x00; returns the number of bytes written,
 * or 0 for an unknown type. wire needs PROTO_MAX_ENCODED bytes. */
size_t proto_encode(const proto_frame_t *frame, uint8_t *wire);

/* Check and parse a decoded body: CRC first (nothing in a body that fails it is trusted),
 * then version, type and the type's fixed length. */
enum proto_result proto_unpack(const uint8_t *body, size_t n, proto_frame_t *out);

/* Stream receiver: feed bytes one at a time; frames end at 0x00. */
typedef struct {
    uint8_t buf[PROTO_MAX_WIRE];
    uint8_t len;
    uint8_t overflow; /* more than PROTO_MAX_WIRE bytes since the last delimiter */
    uint16_t crc_errors;
    uint16_t framing_errors;
    uint16_t frames_ok;
} proto_rx_t;

void proto_rx_init(proto_rx_t *rx);

/* Feed one byte. Returns 1 when a valid frame was completed into *out, 0 otherwise (a
 * dropped frame is counted in crc_errors / framing_errors). Empty frames (0x00 0x00) are
 * ignored, so a sender may prefix a delimiter to resynchronise. */
int proto_rx_feed(proto_rx_t *rx, uint8_t byte, proto_frame_t *out);

#ifdef __cplusplus
}
#endif

#endif /* AUV_PROTOCOL_H */
