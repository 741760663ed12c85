// wakeline ALL firmware: three MS5837-02BA behind a TCA9548A I2C mux and an HG-C1400 laser on A0.
// Streams raw readings; all arithmetic (compensation, unwrapping, clock mapping) is the edge's.
//
// Wire format (schema/src/serial.rs is the reference): each frame is
//   COBS(body || crc16_le(body)) || 0x00,  body = type || payload, CRC-16/CCITT-FALSE.
//   0x01 sample: counter u16, micros u32, n u8, n x (D1 u24, D2 u24), laser_adc u16, flags u8
//   0x02 PROM:   sensor u8, C0..C6 u16
//   0x03 hello:  firmware u16, sensors u8, osr u16, period_us u32
// Host -> board: 0x10 = send the PROMs again (same framing).
// Trial markers (0x04) come from the guide controller in the simulated testbed; this firmware
// does not produce them, so the edge falls back to a fixed still-water baseline.
//
// Not yet run on hardware: the layout is checked against the Rust codec only by review.

#include <Wire.h>

const uint8_t MUX_ADDR = 0x70, MS_ADDR = 0x76, N = 3;
const uint8_t CHANNEL[N] = {0, 1, 2};
const uint8_t CMD_D1_4096 = 0x48, CMD_D2_4096 = 0x58;
const uint16_t OSR = 4096;
const uint32_t PERIOD_US = 20000;   // 50 Hz
const uint16_t FIRMWARE = 1;

uint16_t prom[N][7];
uint16_t counter = 0;
uint8_t body[64], enc[80], cmd[16];
uint8_t cmdLen = 0;

uint16_t crc16(const uint8_t *d, uint8_t n) {
  uint16_t crc = 0xFFFF;
  while (n--) {
    crc ^= (uint16_t)(*d++) << 8;
    for (uint8_t i = 0; i < 8; i++) crc = (crc & 0x8000) ? (crc << 1) ^ 0x1021 : crc << 1;
  }
  return crc;
}

void sendBody(uint8_t n) {
  uint16_t crc = crc16(body, n);
  body[n++] = crc & 0xFF;
  body[n++] = crc >> 8;
  uint8_t out = 1, code = 1, codeIdx = 0;
  for (uint8_t i = 0; i < n; i++) {
    if (body[i] == 0) { enc[codeIdx] = code; codeIdx = out++; code = 1; }
    else { enc[out++] = body[i]; if (++code == 0xFF) { enc[codeIdx] = code; codeIdx = out++; code = 1; } }
  }
  enc[codeIdx] = code;
  enc[out++] = 0;
  Serial.write(enc, out);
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
      prom[s][i] = ((uint16_t)Wire.read() << 8) | Wire.read();
    }
  }
}

void sendProms() {
  for (uint8_t s = 0; s < N; s++) {
    uint8_t n = 0;
    body[n++] = 0x02;
    body[n++] = s;
    for (uint8_t i = 0; i < 7; i++) { body[n++] = prom[s][i] & 0xFF; body[n++] = prom[s][i] >> 8; }
    sendBody(n);
  }
}

void pollCommands() {
  while (Serial.available()) {
    uint8_t b = Serial.read();
    if (b != 0) { if (cmdLen < sizeof(cmd)) cmd[cmdLen++] = b; continue; }
    // Decode COBS in place: a request is 1 byte + CRC = 3 bytes, COBS adds 1 (or more with zeros).
    uint8_t dec[8], d = 0, i = 0;
    while (i < cmdLen && d < sizeof(dec)) {
      uint8_t code = cmd[i++];
      for (uint8_t k = 1; k < code && i < cmdLen && d < sizeof(dec); k++) dec[d++] = cmd[i++];
      if (code != 0xFF && i < cmdLen && d < sizeof(dec)) dec[d++] = 0;
    }
    if (d == 3 && crc16(dec, 1) == (uint16_t)(dec[1] | (dec[2] << 8)) && dec[0] == 0x10) sendProms();
    cmdLen = 0;
  }
}

void setup() {
  Serial.begin(115200);
  Wire.begin();
  Wire.setClock(400000);
  readProms();
  uint8_t n = 0;
  body[n++] = 0x03;
  body[n++] = FIRMWARE & 0xFF; body[n++] = FIRMWARE >> 8;
  body[n++] = N;
  body[n++] = OSR & 0xFF; body[n++] = OSR >> 8;
  for (uint8_t i = 0; i < 4; i++) body[n++] = (PERIOD_US >> (8 * i)) & 0xFF;
  sendBody(n);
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
  uint8_t n = 0;
  body[n++] = 0x01;
  body[n++] = counter & 0xFF; body[n++] = counter >> 8;
  for (uint8_t i = 0; i < 4; i++) body[n++] = (t >> (8 * i)) & 0xFF;
  body[n++] = N;
  for (uint8_t s = 0; s < N; s++) {
    for (uint8_t i = 0; i < 3; i++) body[n++] = (d1[s] >> (8 * i)) & 0xFF;
    for (uint8_t i = 0; i < 3; i++) body[n++] = (d2[s] >> (8 * i)) & 0xFF;
  }
  body[n++] = laser & 0xFF; body[n++] = laser >> 8;
  body[n++] = flags;
  sendBody(n);
  counter++;
  pollCommands();
}
