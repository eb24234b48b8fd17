#include "planner.h"

namespace planner {

static uint32_t dv_per_tick(const Profile* p, uint32_t tick_hz) {
  uint32_t dv = p->accel / tick_hz;
  return dv == 0 ? 1 : dv;
}

void start(Profile* p, uint32_t total, uint32_t v_cruise, uint32_t accel, uint32_t tick_hz) {
  p->total = total;
  p->v_cruise = v_cruise == 0 ? 1 : v_cruise;
  p->accel = accel == 0 ? 1 : accel;
  uint32_t dv = dv_per_tick(p, tick_hz);
  p->dv = dv;
  uint32_t vs = 2 * dv;
  if (vs < 50) vs = 50;
  p->v_start = vs < p->v_cruise ? vs : p->v_cruise;
  p->v = p->v_start;
  p->hold = false;
}

uint32_t update(Profile* p, uint32_t done) {
  uint32_t dv = p->dv;
  if (p->hold) {
    p->v = p->v > p->v_start ? (p->v > dv ? p->v - dv : 0) : 0;
    return p->v;
  }
  if (p->v == 0) p->v = p->v_start;
  uint32_t remaining = done >= p->total ? 0 : p->total - done;
  // remaining <= floor(v^2 / 2a) + 1, without the 64-bit division (this runs in the 1 kHz
  // sample interrupt, where AVR's 64-bit division would cost a tenth of the CPU)
  bool decelerate =
      remaining == 0 || 2ULL * p->accel * (uint64_t)(remaining - 1) <= (uint64_t)p->v * p->v;
  if (decelerate) {
    p->v = p->v > p->v_start + dv ? p->v - dv : p->v_start;
  } else if (p->v < p->v_cruise) {
    p->v = p->v + dv < p->v_cruise ? p->v + dv : p->v_cruise;
  } else if (p->v > p->v_cruise) {
    p->v = p->v_cruise;
  }
  return p->v;
}

uint32_t rate_q16(uint32_t steps_per_s, uint32_t step_tick_hz) {
  if (steps_per_s >= step_tick_hz) return 65536UL;
  if (steps_per_s <= 0xFFFFUL) return (steps_per_s << 16) / step_tick_hz;  // 32-bit is enough
  return (uint32_t)(((uint64_t)steps_per_s << 16) / step_tick_hz);
}

uint32_t limit_dominant(const uint32_t* delta, const uint32_t* limit, uint8_t n, uint32_t total) {
  uint64_t best = 0xFFFFFFFFULL;
  for (uint8_t i = 0; i < n; ++i) {
    if (delta[i] == 0) continue;
    uint64_t v = (uint64_t)limit[i] * total / delta[i];
    if (v < best) best = v;
  }
  return (uint32_t)best;
}

}  // namespace planner
