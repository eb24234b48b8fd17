// Settings with defaults, stored in EEPROM with a magic number, version and CRC-8.
#pragma once
#include <stddef.h>
#include <stdint.h>

namespace settings {

enum Index : uint8_t {
  STEPS_X, STEPS_Y, STEPS_Z,
  RATE_X, RATE_Y, RATE_Z,
  ACCEL_X, ACCEL_Y, ACCEL_Z,
  TRAVEL_X, TRAVEL_Y, TRAVEL_Z,
  FORCE_OFFSET, FORCE_N_PER_COUNT, FORCE_LIMIT, CONTACT_THRESHOLD,
  HEARTBEAT_MS, HOME_FEED, HOME_SLOW, HOME_PULLOFF,
  COUNT
};

struct Settings {
  float v[COUNT];
};

struct Info {
  const char* name;
  float fallback;
  float min;
  float max;
};

const Info& info(uint8_t index);
void defaults(Settings* s);
// Index of `name`, or -1.
int find(const char* name);
// Set one value; false when out of range.
bool set(Settings* s, uint8_t index, float value);

const uint16_t MAGIC = 0xBE7C;
const uint8_t LAYOUT = 1;

struct Stored {
  uint16_t magic;
  uint8_t layout;
  Settings s;
  uint8_t crc;
};

uint8_t crc8(const uint8_t* data, size_t n);
void encode(const Settings* s, Stored* out);
// False (and *s left untouched) when the stored block is blank, old or corrupt.
bool decode(const Stored* in, Settings* s);

}  // namespace settings
