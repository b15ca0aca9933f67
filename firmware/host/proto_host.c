/*
 * proto_host.c - host-side driver of the firmware's protocol code (firmware/src/protocol.c),
 * so tests can check the C codec byte for byte against the Python one.
 *
 * Reads one command per line on stdin, prints one JSON line per command on stdout:
 *   encode HELLO <name as 32 hex digits> major minor patch reset_cause period_ms watchdog_ms
 *   encode SENSORS seq t_ms f b l r d u age*6 ax ay az gx gy gz pressure e1 e2 e3 flags
 *   encode MOTORS seq ref_seq pwm1 pwm2 pwm3
 *   encode HEARTBEAT seq
 *   encode STATUS t_ms flags crc framing rx_overruns loop_overruns last_motor_seq
 *                 reset_cause frames_ok
 *       -> {"body":"<hex>","wire":"<hex>"}
 *   decode <hex>   (the bytes are fed to a fresh stream receiver)
 *       -> {"frames":[{"type":"...","fields":{...}}],"crc_errors":n,"framing_errors":n,
 *           "frames_ok":n}
 *   cobs <hex>     -> {"cobs":"<hex>"}        crc <hex> -> {"crc":n}
 * Errors print {"error":"..."}.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol.h"

#define MAX_BYTES 4096

static const char *TYPE_NAMES[] = {"?", "HELLO", "SENSORS", "MOTORS", "HEARTBEAT", "STATUS"};

static int hexval(int c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* Parse a hex string into out; returns the byte count or -1. */
static int parse_hex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    if (s == NULL) return 0;
    while (s[0] && s[1]) {
        int hi = hexval(s[0]), lo = hexval(s[1]);
        if (hi < 0 || lo < 0 || n >= cap) return -1;
        out[n++] = (uint8_t)(hi * 16 + lo);
        s += 2;
    }
    return s[0] ? -1 : (int)n;
}

static void print_hex(const uint8_t *b, size_t n)
{
    for (size_t i = 0; i < n; i++) printf("%02x", b[i]);
}

/* Read count integers from the remaining tokens. */
static int ints(long long *v, int count)
{
    for (int i = 0; i < count; i++) {
        char *tok = strtok(NULL, " \t\r\n");
        if (tok == NULL) return -1;
        char *end;
        v[i] = strtoll(tok, &end, 0);
        if (*end) return -1;
    }
    return 0;
}

static int cmd_encode(void)
{
    char *type = strtok(NULL, " \t\r\n");
    long long v[40];
    proto_frame_t f;
    memset(&f, 0, sizeof(f));
    if (type == NULL) return -1;
    if (strcmp(type, "HELLO") == 0) {
        uint8_t name[16];
        memset(name, 0, sizeof(name));
        if (parse_hex(strtok(NULL, " \t\r\n"), name, sizeof(name)) < 0 || ints(v, 6)) return -1;
        f.type = PROTO_HELLO;
        memcpy(f.u.hello.name, name, 16);
        f.u.hello.major = (uint8_t)v[0];
        f.u.hello.minor = (uint8_t)v[1];
        f.u.hello.patch = (uint8_t)v[2];
        f.u.hello.reset_cause = (uint8_t)v[3];
        f.u.hello.sensor_period_ms = (uint16_t)v[4];
        f.u.hello.watchdog_ms = (uint16_t)v[5];
    } else if (strcmp(type, "SENSORS") == 0) {
        if (ints(v, 2 + 6 + 6 + 3 + 3 + 1 + 3 + 1)) return -1;
        proto_sensors_t *s = &f.u.sensors;
        f.type = PROTO_SENSORS;
        int i = 0;
        s->seq = (uint16_t)v[i++];
        s->t_ms = (uint32_t)v[i++];
        for (int k = 0; k < 6; k++) s->sonar_mm[k] = (uint16_t)v[i++];
        for (int k = 0; k < 6; k++) s->sonar_age_ms[k] = (uint16_t)v[i++];
        for (int k = 0; k < 3; k++) s->accel[k] = (int16_t)v[i++];
        for (int k = 0; k < 3; k++) s->gyro[k] = (int16_t)v[i++];
        s->pressure = (uint32_t)v[i++];
        for (int k = 0; k < 3; k++) s->encoders[k] = (int32_t)v[i++];
        s->flags = (uint16_t)v[i++];
    } else if (strcmp(type, "MOTORS") == 0) {
        if (ints(v, 5)) return -1;
        f.type = PROTO_MOTORS;
        f.u.motors.seq = (uint16_t)v[0];
        f.u.motors.ref_seq = (uint16_t)v[1];
        for (int k = 0; k < 3; k++) f.u.motors.pwm[k] = (int16_t)v[2 + k];
    } else if (strcmp(type, "HEARTBEAT") == 0) {
        if (ints(v, 1)) return -1;
        f.type = PROTO_HEARTBEAT;
        f.u.heartbeat.seq = (uint16_t)v[0];
    } else if (strcmp(type, "STATUS") == 0) {
        if (ints(v, 9)) return -1;
        proto_status_t *s = &f.u.status;
        f.type = PROTO_STATUS;
        s->t_ms = (uint32_t)v[0];
        s->flags = (uint16_t)v[1];
        s->crc_errors = (uint16_t)v[2];
        s->framing_errors = (uint16_t)v[3];
        s->rx_overruns = (uint16_t)v[4];
        s->loop_overruns = (uint16_t)v[5];
        s->last_motor_seq = (uint16_t)v[6];
        s->reset_cause = (uint8_t)v[7];
        s->frames_ok = (uint16_t)v[8];
    } else {
        return -1;
    }
    uint8_t body[PROTO_MAX_BODY], wire[PROTO_MAX_ENCODED];
    size_t nb = proto_pack(&f, body);
    size_t nw = proto_encode(&f, wire);
    printf("{\"body\":\"");
    print_hex(body, nb);
    printf("\",\"wire\":\"");
    print_hex(wire, nw);
    printf("\"}\n");
    return 0;
}

static void print_list_u(const char *key, const uint16_t *v, int n)
{
    printf("\"%s\":[", key);
    for (int k = 0; k < n; k++) printf("%s%u", k ? "," : "", (unsigned)v[k]);
    printf("]");
}

static void print_list_i(const char *key, const int16_t *v, int n)
{
    printf("\"%s\":[", key);
    for (int k = 0; k < n; k++) printf("%s%d", k ? "," : "", (int)v[k]);
    printf("]");
}

static void print_frame(const proto_frame_t *f)
{
    printf("{\"type\":\"%s\",\"fields\":{", TYPE_NAMES[f->type <= 5 ? f->type : 0]);
    switch (f->type) {
    case PROTO_HELLO: {
        const proto_hello_t *h = &f->u.hello;
        int end = 16;
        while (end > 0 && h->name[end - 1] == 0) end--;
        printf("\"name\":\"");
        for (int i = 0; i < end; i++) {
            unsigned char c = (unsigned char)h->name[i];
            if (c >= 0x20 && c < 0x7f && c != '"' && c != '\\') putchar(c);
            else printf("\\u%04x", c);
        }
        printf("\",\"major\":%u,\"minor\":%u,\"patch\":%u,\"reset_cause\":%u,"
               "\"sensor_period_ms\":%u,\"watchdog_ms\":%u",
               h->major, h->minor, h->patch, h->reset_cause, h->sensor_period_ms,
               h->watchdog_ms);
        break;
    }
    case PROTO_SENSORS: {
        const proto_sensors_t *s = &f->u.sensors;
        printf("\"seq\":%u,\"t_ms\":%lu,", s->seq, (unsigned long)s->t_ms);
        print_list_u("sonar_mm", s->sonar_mm, 6);
        printf(",");
        print_list_u("sonar_age_ms", s->sonar_age_ms, 6);
        printf(",");
        print_list_i("accel", s->accel, 3);
        printf(",");
        print_list_i("gyro", s->gyro, 3);
        printf(",\"pressure\":%lu,\"encoders\":[%ld,%ld,%ld],\"flags\":%u",
               (unsigned long)s->pressure, (long)s->encoders[0], (long)s->encoders[1],
               (long)s->encoders[2], s->flags);
        break;
    }
    case PROTO_MOTORS:
        printf("\"seq\":%u,\"ref_seq\":%u,", f->u.motors.seq, f->u.motors.ref_seq);
        print_list_i("pwm", f->u.motors.pwm, 3);
        break;
    case PROTO_HEARTBEAT:
        printf("\"seq\":%u", f->u.heartbeat.seq);
        break;
    case PROTO_STATUS: {
        const proto_status_t *s = &f->u.status;
        printf("\"t_ms\":%lu,\"flags\":%u,\"crc_errors\":%u,\"framing_errors\":%u,"
               "\"rx_overruns\":%u,\"loop_overruns\":%u,\"last_motor_seq\":%u,"
               "\"reset_cause\":%u,\"frames_ok\":%u",
               (unsigned long)s->t_ms, s->flags, s->crc_errors, s->framing_errors,
               s->rx_overruns, s->loop_overruns, s->last_motor_seq, s->reset_cause,
               s->frames_ok);
        break;
    }
    default:
        break;
    }
    printf("}}");
}

static int cmd_decode(void)
{
    static uint8_t bytes[MAX_BYTES];
    int n = parse_hex(strtok(NULL, " \t\r\n"), bytes, sizeof(bytes));
    if (n < 0) return -1;
    proto_rx_t rx;
    proto_rx_init(&rx);
    proto_frame_t f;
    int first = 1;
    printf("{\"frames\":[");
    for (int i = 0; i < n; i++) {
        if (proto_rx_feed(&rx, bytes[i], &f)) {
            if (!first) printf(",");
            print_frame(&f);
            first = 0;
        }
    }
    printf("],\"crc_errors\":%u,\"framing_errors\":%u,\"frames_ok\":%u}\n", rx.crc_errors,
           rx.framing_errors, rx.frames_ok);
    return 0;
}

int main(void)
{
    static char line[16384];
    static uint8_t bytes[MAX_BYTES], out[MAX_BYTES + MAX_BYTES / 254 + 2];
    while (fgets(line, sizeof(line), stdin)) {
        char *cmd = strtok(line, " \t\r\n");
        int rc = 0;
        if (cmd == NULL) continue;
        if (strcmp(cmd, "encode") == 0) {
            rc = cmd_encode();
        } else if (strcmp(cmd, "decode") == 0) {
            rc = cmd_decode();
        } else if (strcmp(cmd, "cobs") == 0) {
            int n = parse_hex(strtok(NULL, " \t\r\n"), bytes, sizeof(bytes));
            if (n < 0) {
                rc = -1;
            } else {
                size_t m = proto_cobs_encode(bytes, (size_t)n, out);
                printf("{\"cobs\":\"");
                print_hex(out, m);
                printf("\"}\n");
            }
        } else if (strcmp(cmd, "crc") == 0) {
            int n = parse_hex(strtok(NULL, " \t\r\n"), bytes, sizeof(bytes));
            if (n < 0) rc = -1;
            else printf("{\"crc\":%u}\n", proto_crc16(bytes, (size_t)n));
        } else {
            rc = -1;
        }
        if (rc) printf("{\"error\":\"bad command\"}\n");
        fflush(stdout);
    }
    return 0;
}
