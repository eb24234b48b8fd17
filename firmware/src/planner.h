// Trapezoidal velocity profile on a move's dominant axis (pure; host-testable).
#pragma once
#include <stdint.h>

namespace planner {

struct Profile {
  uint32_t total;     // steps of the dominant axis
  uint32_t v;         // current rate, steps/s (0 = paused)
  uint32_t v_cruise;  // steps/s
  uint32_t v_start;   // steps/s: the rate a stepper can start and stop at without ramping
  uint32_t accel;     // steps/s^2
  uint32_t dv;        // rate change per tick, steps/s
  bool hold;          // feed hold: decelerate to 0 and wait
};

// Start a move of `total` dominant steps.
void start(Profile* p, uint32_t total, uint32_t v_cruise, uint32_t accel, uint32_t tick_hz);

// Advance the profile by one tick (of the `tick_hz` given to start) given `done` dominant
// steps so far. Returns the new rate in steps/s (0 while held).
uint32_t update(Profile* p, uint32_t done);

// Steps per step-generator tick, Q16 fixed point.
uint32_t rate_q16(uint32_t steps_per_s, uint32_t step_tick_hz);

// Largest dominant rate (steps/s) that keeps every axis within its own limit.
// delta: steps per axis (absolute); limit: steps/s per axis. n: axes.
uint32_t limit_dominant(const uint32_t* delta, const uint32_t* limit, uint8_t n, uint32_t total);

}  // namespace planner
