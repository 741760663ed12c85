// The firmware's frame code (wakeline_frame.h) built for the host, so a test can compare its bytes
// with the edge's codec (services/edge/tests/firmware.rs). One request per line on stdin, one
// answer per line on stdout:
//   S counter micros n d1_0 d2_0 ... d1_n-1 d2_n-1 laser flags  -> the sample's frame, hex
//   P sensor c0 c1 c2 c3 c4 c5 c6                               -> the PROM frame, hex
//   H firmware sensors osr period_us                            -> the hello frame, hex
//   C hexbytes                                                  -> wl_decode_command's answer
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../wakeline_all/wakeline_frame.h"

static void print_frame(uint8_t *body, uint8_t n) {
  uint8_t enc[WL_FRAME_MAX];
  uint8_t len = wl_frame(body, n, enc);
  for (uint8_t i = 0; i < len; i++) printf("%02x", enc[i]);
  printf("\n");
}

int main(void) {
  char line[1024];
  uint8_t body[WL_BODY_MAX + 2];
  while (fgets(line, sizeof line, stdin)) {
    char *p = line + 1;
    char *end;
    switch (line[0]) {
      case 'S': {
        unsigned long counter = strtoul(p, &end, 10), micros = strtoul(end, &end, 10);
        unsigned long n = strtoul(end, &end, 10);
        if (n > WL_MAX_SENSORS) { printf("error\n"); break; }
        uint32_t d1[WL_MAX_SENSORS], d2[WL_MAX_SENSORS];
        for (unsigned long s = 0; s < n; s++) {
          d1[s] = (uint32_t)strtoul(end, &end, 10);
          d2[s] = (uint32_t)strtoul(end, &end, 10);
        }
        unsigned long laser = strtoul(end, &end, 10), flags = strtoul(end, &end, 10);
        print_frame(body, wl_sample_body(body, (uint16_t)counter, (uint32_t)micros, (uint8_t)n, d1, d2,
                                         (uint16_t)laser, (uint8_t)flags));
        break;
      }
      case 'P': {
        unsigned long sensor = strtoul(p, &end, 10);
        uint16_t w[7];
        for (int i = 0; i < 7; i++) w[i] = (uint16_t)strtoul(end, &end, 10);
        print_frame(body, wl_prom_body(body, (uint8_t)sensor, w));
        break;
      }
      case 'H': {
        unsigned long fw = strtoul(p, &end, 10), sensors = strtoul(end, &end, 10);
        unsigned long osr = strtoul(end, &end, 10), period = strtoul(end, &end, 10);
        print_frame(body, wl_hello_body(body, (uint16_t)fw, (uint8_t)sensors, (uint16_t)osr, (uint32_t)period));
        break;
      }
      case 'C': {
        uint8_t chunk[64];
        uint8_t len = 0;
        while (*p == ' ') p++;
        while (p[0] && p[1] && p[0] != '\n' && len < sizeof chunk) {
          char hex[3] = {p[0], p[1], 0};
          chunk[len++] = (uint8_t)strtoul(hex, NULL, 16);
          p += 2;
        }
        printf("%d\n", wl_decode_command(chunk, len));
        break;
      }
      default:
        printf("error\n");
    }
    fflush(stdout);
  }
  return 0;
}
