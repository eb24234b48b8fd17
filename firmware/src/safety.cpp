#include "safety.h"

#include "protocol.h"

namespace safety {

const char* alarm_text(uint8_t code) {
  switch (code) {
    case A_HARD_LIMIT: return "hard_limit";
    case A_FORCE_LIMIT: return "force_limit";
    case A_ESTOP_PIN: return "estop_pin";
    case A_HOST_ESTOP: return "host_estop";
    case A_HEARTBEAT: return "heartbeat";
    case A_WATCHDOG: return "watchdog";
    default: return "none";
  }
}

bool loses_position(uint8_t code) {
  return code == A_HARD_LIMIT || code == A_ESTOP_PIN || code == A_HOST_ESTOP ||
         code == A_WATCHDOG;
}

bool latch(State* s, uint8_t code) {
  if (code == A_NONE) return false;
  if (loses_position(code)) s->homed = false;
  if (s->alarm != A_NONE) return false;
  s->alarm = code;
  return true;
}

uint8_t unlock(State* s, bool estop_active) {
  if (estop_active) return proto::E_ESTOP_ACTIVE;
  s->alarm = A_NONE;
  return proto::E_NONE;
}

void homed_ok(State* s) {
  s->alarm = A_NONE;
  s->homed = true;
}

uint8_t motion_error(const State* s, bool needs_homing) {
  if (s->alarm != A_NONE) return proto::E_ALARM;
  if (needs_homing && !s->homed) return proto::E_NOT_HOMED;
  return proto::E_NONE;
}

bool heartbeat_expired(uint32_t now_ms, uint32_t last_rx_ms, uint32_t timeout_ms) {
  return (uint32_t)(now_ms - last_rx_ms) > timeout_ms;
}

}  // namespace safety
