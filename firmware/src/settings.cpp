#include "settings.h"

#include <string.h>

namespace settings {

static const Info TABLE[COUNT] = {
    {"steps_x", 320.0f, 1.0f, 10000.0f},
    {"steps_y", 320.0f, 1.0f, 10000.0f},
    {"steps_z", 400.0f, 1.0f, 10000.0f},
    {"rate_x", 25.0f, 0.1f, 60.0f},
    {"rate_y", 25.0f, 0.1f, 60.0f},
    {"rate_z", 10.0f, 0.1f, 40.0f},
    {"accel_x", 200.0f, 1.0f, 2000.0f},
    {"accel_y", 200.0f, 1.0f, 2000.0f},
    {"accel_z", 200.0f, 1.0f, 2000.0f},
    {"travel_x", 200.0f, 1.0f, 1000.0f},
    {"travel_y", 200.0f, 1.0f, 1000.0f},
    {"travel_z", 80.0f, 1.0f, 500.0f},
    {"force_offset", 118.0f, 0.0f, 1023.0f},
    {"force_n_per_count", 0.006782f, 0.0001f, 1.0f},
    {"force_limit", 4.5f, 0.05f, 20.0f},
    {"contact_threshold", 0.05f, 0.001f, 5.0f},
    {"heartbeat_ms", 500.0f, 50.0f, 10000.0f},
    {"home_feed", 5.0f, 0.1f, 40.0f},
    {"home_slow", 1.0f, 0.05f, 10.0f},
    {"home_pulloff", 2.0f, 0.5f, 20.0f},
};

const Info& info(uint8_t index) { return TABLE[index]; }

void defaults(Settings* s) {
  for (uint8_t i = 0; i < COUNT; ++i) s->v[i] = TABLE[i].fallback;
}

int find(const char* name) {
  for (uint8_t i = 0; i < COUNT; ++i)
    if (strcmp(name, TABLE[i].name) == 0) return i;
  return -1;
}

bool set(Settings* s, uint8_t index, float value) {
  if (index >= COUNT) return false;
  if (!(value >= TABLE[index].min && value <= TABLE[index].max)) return false;
  s->v[index] = value;
  return true;
}

uint8_t crc8(const uint8_t* data, size_t n) {
  uint8_t crc = 0;
  for (size_t i = 0; i < n; ++i) {
    crc ^= data[i];
    for (uint8_t b = 0; b < 8; ++b) crc = (crc & 0x80) ? (uint8_t)((crc << 1) ^ 0x07) : (uint8_t)(crc << 1);
  }
  return crc;
}

void encode(const Settings* s, Stored* out) {
  out->magic = MAGIC;
  out->layout = LAYOUT;
  out->s = *s;
  out->crc = crc8((const uint8_t*)&out->s, sizeof(out->s));
}

bool decode(const Stored* in, Settings* s) {
  if (in->magic != MAGIC || in->layout != LAYOUT) return false;
  if (crc8((const uint8_t*)&in->s, sizeof(in->s)) != in->crc) return false;
  for (uint8_t i = 0; i < COUNT; ++i)
    if (!(in->s.v[i] >= TABLE[i].min && in->s.v[i] <= TABLE[i].max)) return false;
  *s = in->s;
  return true;
}

}  // namespace settings
