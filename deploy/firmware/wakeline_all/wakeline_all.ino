// wakeline ALL firmware: three MS5837-02BA behind a TCA9548A I2C mux and an HG-C1400 laser on A0.
// Streams raw readings; all arithmetic (compensation, unwrapping, clock mapping) is the edge's.
//
// Wire format: wakeline_frame.h (the frame code, shared with the host test that compares its
// bytes with the edge's codec in schema/src/serial.rs).
// Trial markers (0x04) come from the guide controller in the simulated testbed; this firmware
// does not produce them, so the edge falls back to a fixed still-water baseline.
//
// Compiled for an Arduino Uno by deploy/firmware/build; not yet run on hardware.

#include <Wire.h>
#include "wakeline_frame.h"

const uint8_t MUX_ADDR = 0x70, MS_ADDR = 0x76, N = 3;
const uint8_t CHANNEL[N] = {0, 1, 2};
const uint8_t CMD_D1_4096 = 0x48, CMD_D2_4096 = 0x58;
const uint16_t OSR = 4096;
const uint32_t PERIOD_US = 20000;   // 50 Hz
const uint16_t FIRMWARE = 1;

uint16_t prom[N][7];
uint16_t counter = 0;
uint8_t body[WL_BODY_MAX + 2], enc[WL_FRAME_MAX], cmd[16];
uint8_t cmdLen = 0;

void sendBody(uint8_t n) {
  uint8_t len = wl_frame(body, n, enc);
  Serial.write(enc, len);
}

void select(uint8_t ch) { Wire.beginTransmission(MUX_ADDR); Wire.write(1 << ch); Wire.endTransmission(); }
void command(uint8_t c) { Wire.beginTransmission(MS_ADDR); Wire.write(c); Wire.endTransmission(); }

uint32_t readAdc(bool &ok) {
  command(0x00);
  ok = Wire.requestFrom(MS_ADDR, (uint8_t)3) == 3;
  uint32_t v = 0;
  for (uint8_t i = 0; i < 3 && Wire.available(); i++) v = (v << 8) | Wire.read();
  return v;
}

void readProms() {
  for (uint8_t s = 0; s < N; s++) {
    select(CHANNEL[s]);
    command(0x1E);  // reset
    delay(10);
    for (uint8_t i = 0; i < 7; i++) {
      command(0xA0 + 2 * i);
      Wire.requestFrom(MS_ADDR, (uint8_t)2);
      uint16_t hi = Wire.read();  // two statements: C++ leaves the order of operands open
      uint16_t lo = Wire.read();
      prom[s][i] = (hi << 8) | lo;
    }
  }
}

void sendProms() {
  for (uint8_t s = 0; s < N; s++) sendBody(wl_prom_body(body, s, prom[s]));
}

void pollCommands() {
  while (Serial.available()) {
    uint8_t b = Serial.read();
    if (b != 0) {
      if (cmdLen < sizeof(cmd)) cmd[cmdLen++] = b;
      continue;
    }
    if (wl_decode_command(cmd, cmdLen) == WL_CMD_REQUEST_PROM) sendProms();
    cmdLen = 0;
  }
}

void setup() {
  Serial.begin(115200);
  Wire.begin();
  Wire.setClock(400000);
  readProms();
  sendBody(wl_hello_body(body, FIRMWARE, N, OSR, PERIOD_US));
  sendProms();
}

void loop() {
  static uint32_t next = micros();
  while ((int32_t)(micros() - next) < 0) pollCommands();
  uint32_t t = micros();
  next += PERIOD_US;
  uint32_t d1[N], d2[N];
  uint8_t flags = 0;
  bool ok;
  // Pipelined: start every sensor's D1 conversion, wait once, read all; then the same for D2.
  for (uint8_t s = 0; s < N; s++) { select(CHANNEL[s]); command(CMD_D1_4096); }
  delayMicroseconds(9100);
  for (uint8_t s = 0; s < N; s++) { select(CHANNEL[s]); d1[s] = readAdc(ok); if (!ok) flags |= 1 << s; }
  for (uint8_t s = 0; s < N; s++) { select(CHANNEL[s]); command(CMD_D2_4096); }
  delayMicroseconds(9100);
  for (uint8_t s = 0; s < N; s++) { select(CHANNEL[s]); d2[s] = readAdc(ok); if (!ok) flags |= 1 << s; }
  uint16_t laser = analogRead(A0);
  sendBody(wl_sample_body(body, counter, t, N, d1, d2, laser, flags));
  counter++;
  pollCommands();
}
