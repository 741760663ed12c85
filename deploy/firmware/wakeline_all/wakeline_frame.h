// wakeline's serial frames, as the ALL firmware writes them: plain C (C99 and C++), no Arduino
// headers, so the same code compiles for the board (wakeline_all.ino) and for the host
// (deploy/firmware/host/frames.c), where a test compares its bytes with the edge's codec
// (schema/src/serial.rs is the reference).
//
// A frame is COBS(body || crc16_le(body)) || 0x00, body = type || payload, CRC-16/CCITT-FALSE.
//   0x01 sample: counter u16, micros u32, n u8, n x (D1 u24, D2 u24), laser_adc u16, flags u8
//   0x02 PROM:   sensor u8, C0..C6 u16
//   0x03 hello:  firmware u16, sensors u8, osr u16, period_us u32
// Host -> board: 0x10 = send the PROMs again (same framing). Integers are little-endian.
#ifndef WAKELINE_FRAME_H
#define WAKELINE_FRAME_H

#include <stdint.h>

#define WL_TYPE_SAMPLE 0x01
#define WL_TYPE_PROM 0x02
#define WL_TYPE_HELLO 0x03
#define WL_CMD_REQUEST_PROM 0x10
// The longest body: a sample of 8 sensors is 1 + 7 + 48 + 3 = 59 bytes, plus the CRC.
#define WL_MAX_SENSORS 8
#define WL_BODY_MAX 64
// COBS adds one byte per 254 and the delimiter one more.
#define WL_FRAME_MAX (WL_BODY_MAX + 2 + 2 + 1)

static inline uint16_t wl_crc16(const uint8_t *d, uint8_t n) {
  uint16_t crc = 0xFFFF;
  while (n--) {
    crc ^= (uint16_t)(*d++) << 8;
    for (uint8_t i = 0; i < 8; i++) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
  }
  return crc;
}

static inline uint8_t wl_put_u16(uint8_t *b, uint8_t n, uint16_t v) {
  b[n++] = v & 0xFF;
  b[n++] = v >> 8;
  return n;
}

static inline uint8_t wl_put_u24(uint8_t *b, uint8_t n, uint32_t v) {
  for (uint8_t i = 0; i < 3; i++) b[n++] = (v >> (8 * i)) & 0xFF;
  return n;
}

static inline uint8_t wl_put_u32(uint8_t *b, uint8_t n, uint32_t v) {
  for (uint8_t i = 0; i < 4; i++) b[n++] = (v >> (8 * i)) & 0xFF;
  return n;
}

// Frames `n` body bytes (n <= WL_BODY_MAX; `body` must have room for the 2 CRC bytes after them)
// into `enc` (room for WL_FRAME_MAX); returns the frame's length, delimiter included.
static inline uint8_t wl_frame(uint8_t *body, uint8_t n, uint8_t *enc) {
  uint16_t crc = wl_crc16(body, n);
  n = wl_put_u16(body, n, crc);
  uint8_t out = 1, code = 1, codeIdx = 0;
  for (uint8_t i = 0; i < n; i++) {
    if (body[i] == 0) {
      enc[codeIdx] = code;
      codeIdx = out++;
      code = 1;
    } else {
      enc[out++] = body[i];
      if (++code == 0xFF) {
        enc[codeIdx] = code;
        codeIdx = out++;
        code = 1;
      }
    }
  }
  enc[codeIdx] = code;
  enc[out++] = 0;
  return out;
}

// A sample's body; `n` sensors (at most WL_MAX_SENSORS), D1 and D2 24-bit words.
static inline uint8_t wl_sample_body(uint8_t *b, uint16_t counter, uint32_t micros, uint8_t n,
                                     const uint32_t *d1, const uint32_t *d2, uint16_t laser,
                                     uint8_t flags) {
  uint8_t k = 0;
  b[k++] = WL_TYPE_SAMPLE;
  k = wl_put_u16(b, k, counter);
  k = wl_put_u32(b, k, micros);
  b[k++] = n;
  for (uint8_t s = 0; s < n; s++) {
    k = wl_put_u24(b, k, d1[s]);
    k = wl_put_u24(b, k, d2[s]);
  }
  k = wl_put_u16(b, k, laser);
  b[k++] = flags;
  return k;
}

static inline uint8_t wl_prom_body(uint8_t *b, uint8_t sensor, const uint16_t *words) {
  uint8_t k = 0;
  b[k++] = WL_TYPE_PROM;
  b[k++] = sensor;
  for (uint8_t i = 0; i < 7; i++) k = wl_put_u16(b, k, words[i]);
  return k;
}

static inline uint8_t wl_hello_body(uint8_t *b, uint16_t firmware, uint8_t sensors, uint16_t osr,
                                    uint32_t period_us) {
  uint8_t k = 0;
  b[k++] = WL_TYPE_HELLO;
  k = wl_put_u16(b, k, firmware);
  b[k++] = sensors;
  k = wl_put_u16(b, k, osr);
  k = wl_put_u32(b, k, period_us);
  return k;
}

// Decodes one host -> board chunk (the bytes before a 0x00): the command byte, or -1 when the
// chunk is not one well-formed, CRC-checked command.
static inline int wl_decode_command(const uint8_t *chunk, uint8_t len) {
  uint8_t dec[8], d = 0, i = 0;
  while (i < len) {
    uint8_t code = chunk[i++];
    if (code == 0) return -1;
    for (uint8_t k = 1; k < code; k++) {
      if (i >= len || d >= sizeof(dec)) return -1;
      dec[d++] = chunk[i++];
    }
    if (code != 0xFF && i < len) {
      if (d >= sizeof(dec)) return -1;
      dec[d++] = 0;
    }
  }
  if (d != 3 || wl_crc16(dec, 1) != (uint16_t)(dec[1] | (dec[2] << 8))) return -1;
  return dec[0];
}

#endif
