// Alarm state machine (pure; host-testable). Alarms latch until UNLOCK or a good HOME.
#pragma once
#include <stdint.h>

namespace safety {

enum Alarm : uint8_t {
  A_NONE = 0,
  A_HARD_LIMIT = 1,
  A_FORCE_LIMIT = 2,
  A_ESTOP_PIN = 3,
  A_HOST_ESTOP = 4,
  A_HEARTBEAT = 5,
  A_WATCHDOG = 6,
};

const char* alarm_text(uint8_t code);

// Whether the stage may have lost its position (so it must be homed again).
bool loses_position(uint8_t code);

struct State {
  uint8_t alarm = A_NONE;
  bool homed = false;
};

// Latch `code` (the first alarm stays reported). Returns true if this call latched it.
bool latch(State* s, uint8_t code);

// UNLOCK: refused (returns proto::E_ESTOP_ACTIVE) while the E-stop input is active.
uint8_t unlock(State* s, bool estop_active);

// A successful HOME clears the alarm and sets homed.
void homed_ok(State* s);

// proto error for a motion command in this state (0 when allowed).
uint8_t motion_error(const State* s, bool needs_homing);

// True when a moving bench has heard nothing from the host for longer than timeout_ms.
bool heartbeat_expired(uint32_t now_ms, uint32_t last_rx_ms, uint32_t timeout_ms);

}  // namespace safety
