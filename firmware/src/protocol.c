/*
 * protocol.c - wire protocol v1 (docs/protocol.md): CRC, COBS, packing and a stream receiver.
 * Plain C99; no I/O, no globals, no allocation.
 */
#include "protocol.h"

#include <string.h>

uint16_t proto_crc16(const uint8_t *data, size_t n)
{
    uint16_t crc = 0xFFFF;
    for (size_t i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (uint8_t b = 0; b < 8; b++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t proto_cobs_encode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t code_at = 0; /* where the current block's code byte goes */
    size_t o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            code++;
            if (code == 0xFF) {
                /* a full block of 254 data bytes; start a new one only if data remains */
                out[code_at] = code;
                code = 1;
                if (i + 1 < n) {
                    code_at = o++;
                } else {
                    return o;
                }
            }
        }
    }
    out[code_at] = code;
    return o;
}

int proto_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap)
{
    size_t i = 0;
    size_t o = 0;
    while (i < n) {
        uint8_t code = in[i++];
        if (code == 0) {
            return -1;
        }
        for (uint8_t k = 1; k < code; k++) {
            if (i >= n || in[i] == 0 || o >= cap) {
                return -1;
            }
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < n) {
            if (o >= cap) {
                return -1;
            }
            out[o++] = 0;
        }
    }
    return (int)o;
}

size_t proto_payload_len(uint8_t type)
{
    switch (type) {
    case PROTO_HELLO: return PROTO_LEN_HELLO;
    case PROTO_SENSORS: return PROTO_LEN_SENSORS;
    case PROTO_MOTORS: return PROTO_LEN_MOTORS;
    case PROTO_HEARTBEAT: return PROTO_LEN_HEARTBEAT;
    case PROTO_STATUS: return PROTO_LEN_STATUS;
    default: return 0;
    }
}

/* Little-endian writers and readers: byte by byte, so the host's endianness never matters. */
static uint8_t *put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}

static uint8_t *put32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
    return p + 4;
}

static uint16_t get16(const uint8_t *p)
{
    return (uint16_t)(p[0] | ((uint16_t)p[1] << 8));
}

static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

size_t proto_pack(const proto_frame_t *f, uint8_t *body)
{
    size_t len = proto_payload_len(f->type);
    if (len == 0) {
        return 0;
    }
    uint8_t *p = body;
    *p++ = PROTO_VERSION;
    *p++ = f->type;
    switch (f->type) {
    case PROTO_HELLO: {
        const proto_hello_t *h = &f->u.hello;
        memcpy(p, h->name, 16);
        p += 16;
        *p++ = h->major;
        *p++ = h->minor;
        *p++ = h->patch;
        *p++ = h->reset_cause;
        p = put16(p, h->sensor_period_ms);
        p = put16(p, h->watchdog_ms);
        break;
    }
    case PROTO_SENSORS: {
        const proto_sensors_t *s = &f->u.sensors;
        p = put16(p, s->seq);
        p = put32(p, s->t_ms);
        for (int k = 0; k < 6; k++) p = put16(p, s->sonar_mm[k]);
        for (int k = 0; k < 6; k++) p = put16(p, s->sonar_age_ms[k]);
        for (int k = 0; k < 3; k++) p = put16(p, (uint16_t)s->accel[k]);
        for (int k = 0; k < 3; k++) p = put16(p, (uint16_t)s->gyro[k]);
        p = put32(p, s->pressure);
        for (int k = 0; k < 3; k++) p = put32(p, (uint32_t)s->encoders[k]);
        p = put16(p, s->flags);
        break;
    }
    case PROTO_MOTORS: {
        const proto_motors_t *m = &f->u.motors;
        p = put16(p, m->seq);
        p = put16(p, m->ref_seq);
        for (int k = 0; k < 3; k++) p = put16(p, (uint16_t)m->pwm[k]);
        break;
    }
    case PROTO_HEARTBEAT:
        p = put16(p, f->u.heartbeat.seq);
        break;
    case PROTO_STATUS: {
        const proto_status_t *s = &f->u.status;
        p = put32(p, s->t_ms);
        p = put16(p, s->flags);
        p = put16(p, s->crc_errors);
        p = put16(p, s->framing_errors);
        p = put16(p, s->rx_overruns);
        p = put16(p, s->loop_overruns);
        p = put16(p, s->last_motor_seq);
        *p++ = s->reset_cause;
        p = put16(p, s->frames_ok);
        break;
    }
    default:
        return 0;
    }
    size_t n = (size_t)(p - body);
    put16(p, proto_crc16(body, n));
    return n + 2;
}

size_t proto_encode(const proto_frame_t *f, uint8_t *wire)
{
    uint8_t body[PROTO_MAX_BODY];
    size_t n = proto_pack(f, body);
    if (n == 0) {
        return 0;
    }
    size_t m = proto_cobs_encode(body, n, wire);
    wire[m] = 0x00;
    return m + 1;
}

enum proto_result proto_unpack(const uint8_t *b, size_t n, proto_frame_t *out)
{
    if (n < 4) {
        return PROTO_ERR_FRAMING; /* too short to hold a header and a CRC */
    }
    if (proto_crc16(b, n - 2) != get16(b + n - 2)) {
        return PROTO_ERR_CRC;
    }
    size_t len = proto_payload_len(b[1]);
    if (b[0] != PROTO_VERSION || len == 0 || n != len + 4) {
        return PROTO_ERR_FRAMING;
    }
    const uint8_t *p = b + 2;
    memset(out, 0, sizeof(*out));
    out->type = b[1];
    switch (b[1]) {
    case PROTO_HELLO: {
        proto_hello_t *h = &out->u.hello;
        memcpy(h->name, p, 16);
        h->major = p[16];
        h->minor = p[17];
        h->patch = p[18];
        h->reset_cause = p[19];
        h->sensor_period_ms = get16(p + 20);
        h->watchdog_ms = get16(p + 22);
        break;
    }
    case PROTO_SENSORS: {
        proto_sensors_t *s = &out->u.sensors;
        s->seq = get16(p);
        s->t_ms = get32(p + 2);
        for (int k = 0; k < 6; k++) s->sonar_mm[k] = get16(p + 6 + 2 * k);
        for (int k = 0; k < 6; k++) s->sonar_age_ms[k] = get16(p + 18 + 2 * k);
        for (int k = 0; k < 3; k++) s->accel[k] = (int16_t)get16(p + 30 + 2 * k);
        for (int k = 0; k < 3; k++) s->gyro[k] = (int16_t)get16(p + 36 + 2 * k);
        s->pressure = get32(p + 42);
        for (int k = 0; k < 3; k++) s->encoders[k] = (int32_t)get32(p + 46 + 4 * k);
        s->flags = get16(p + 58);
        break;
    }
    case PROTO_MOTORS: {
        proto_motors_t *m = &out->u.motors;
        m->seq = get16(p);
        m->ref_seq = get16(p + 2);
        for (int k = 0; k < 3; k++) m->pwm[k] = (int16_t)get16(p + 4 + 2 * k);
        break;
    }
    case PROTO_HEARTBEAT:
        out->u.heartbeat.seq = get16(p);
        break;
    case PROTO_STATUS: {
        proto_status_t *s = &out->u.status;
        s->t_ms = get32(p);
        s->flags = get16(p + 4);
        s->crc_errors = get16(p + 6);
        s->framing_errors = get16(p + 8);
        s->rx_overruns = get16(p + 10);
        s->loop_overruns = get16(p + 12);
        s->last_motor_seq = get16(p + 14);
        s->reset_cause = p[16];
        s->frames_ok = get16(p + 17);
        break;
    }
    default:
        return PROTO_ERR_FRAMING;
    }
    return PROTO_OK;
}

void proto_rx_init(proto_rx_t *rx)
{
    memset(rx, 0, sizeof(*rx));
}

int proto_rx_feed(proto_rx_t *rx, uint8_t byte, proto_frame_t *out)
{
    if (byte != 0x00) {
        if (rx->len < PROTO_MAX_WIRE) {
            rx->buf[rx->len++] = byte;
        } else {
            rx->overflow = 1;
        }
        return 0;
    }
    /* delimiter: judge what came since the last one */
    uint8_t len = rx->len;
    uint8_t overflow = rx->overflow;
    rx->len = 0;
    rx->overflow = 0;
    if (overflow) {
        rx->framing_errors++;
        return 0;
    }
    if (len == 0) {
        return 0;
    }
    uint8_t body[PROTO_MAX_WIRE];
    int n = proto_cobs_decode(rx->buf, len, body, sizeof(body));
    if (n < 0) {
        rx->framing_errors++;
        return 0;
    }
    switch (proto_unpack(body, (size_t)n, out)) {
    case PROTO_OK:
        rx->frames_ok++;
        return 1;
    case PROTO_ERR_CRC:
        rx->crc_errors++;
        return 0;
    default:
        rx->framing_errors++;
        return 0;
    }
}
