// Bench firmware for the Arduino Mega 2560: three stepper axes, a force-guarded probe
// and the safety that holds without the host. PROTOCOL.md defines the wire format.
//
// Timer1 (20 kHz) generates steps; Timer3 (1 kHz) samples the force, checks every
// safety input and updates the velocity profile; loop() parses lines, runs the
// command state machine and streams samples.
#include <Arduino.h>
#include <avr/eeprom.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "config.h"
#include "planner.h"
#include "protocol.h"
#include "safety.h"
#include "settings.h"

using proto::Command;

// ---------------------------------------------------------------- shared state
static settings::Settings cfg;
static safety::State safe;
static proto::LineReader reader;

struct Move {
  volatile bool active;
  volatile bool limit_hit;
  uint8_t stop_on_limit;  // limit bits that end this move (homing)
  int8_t dir[N_AXES];
  uint32_t delta[N_AXES];
  int32_t err[N_AXES];
  uint32_t total;
  volatile uint32_t done;
  volatile uint32_t rate_q16;
  uint32_t acc;
  bool relieving;  // pure +Z: lifting off the sample, allowed over the force limit
};
static Move mv;
static volatile int32_t pos[N_AXES];
static planner::Profile prof;

enum ProbePhase : uint8_t { P_OFF, P_TARE, P_DESCENT, P_DWELL, P_DONE };
enum ProbeReason : uint8_t { R_NONE, R_THRESHOLD, R_DEPTH, R_SOFT, R_FORCE, R_ABORTED };
static const char* const REASONS[] = {"none", "threshold", "depth_limit", "soft_limit",
                                      "force_limit", "aborted"};

static volatile uint8_t probe_phase = P_OFF;
static volatile uint8_t probe_reason = R_NONE;
static volatile uint16_t probe_threshold_counts;
static volatile uint16_t dwell_left_ms;
static volatile uint32_t tare_sum;
static volatile uint8_t tare_n;
static volatile uint16_t tare = 0;
static volatile bool tared = false;
static volatile uint16_t force_limit_counts;
static volatile uint16_t probe_stop_seq = 0;  // sample at which the descent stopped

struct Sample {
  uint16_t seq;
  uint32_t t_us;
  int32_t z;
  uint16_t adc;
};
static volatile Sample ring[SAMPLE_RING];
static volatile uint8_t ring_head = 0, ring_tail = 0;
static volatile uint16_t sample_seq = 0;
static volatile uint16_t samples_sent = 0;
static volatile uint32_t samples_dropped = 0;

static volatile uint16_t adc_latest = 0;
static volatile uint32_t now_ms = 0;
static volatile uint32_t last_rx_ms = 0;
static volatile uint8_t isr_alarm = safety::A_NONE;
static volatile bool homing = false;
static volatile uint8_t homing_mask = 0;  // the limit bit that homing is allowed to trip
static volatile bool busy = false;  // a motion command is running (heartbeat armed)

static uint8_t mcusr_at_boot __attribute__((section(".noinit")));

// Capture the reset cause and stop the watchdog before anything else runs.
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void) {
  mcusr_at_boot = MCUSR;
  MCUSR = 0;
  wdt_disable();
}

// ---------------------------------------------------------------- low level
static inline void drivers_enable(bool on) {
  if (on)
    STEP_PORT &= ~ENABLE_BIT;
  else
    STEP_PORT |= ENABLE_BIT;
}

static inline void halt_now() {
  mv.active = false;
  mv.rate_q16 = 0;
}

static inline bool estop_pin_active() { return (ESTOP_PIN & ESTOP_BIT) != 0; }

// Raise an alarm from an ISR: stop at once; loop() latches and reports it.
static inline void raise_alarm(uint8_t code) {
  halt_now();
  if (code == safety::A_ESTOP_PIN || code == safety::A_HOST_ESTOP) drivers_enable(false);
  if (probe_phase == P_DESCENT || probe_phase == P_TARE || probe_phase == P_DWELL) {
    if (code == safety::A_FORCE_LIMIT)
      probe_reason = R_FORCE;  // overrides a threshold stop in the same sample
    else if (probe_reason == R_NONE)
      probe_reason = R_ABORTED;
    if (probe_phase == P_DESCENT) probe_stop_seq = sample_seq - 1;
    probe_phase = P_DONE;
  }
  if (isr_alarm == safety::A_NONE) isr_alarm = code;
}

ISR(TIMER1_COMPA_vect) {
  STEP_PORT &= ~(STEP_BIT(0) | STEP_BIT(1) | STEP_BIT(2));
  if (!mv.active) return;
  mv.acc += mv.rate_q16;
  if (mv.acc < 65536UL) return;
  mv.acc -= 65536UL;
  if (mv.stop_on_limit && (LIMIT_PIN & mv.stop_on_limit)) {
    mv.limit_hit = true;
    mv.active = false;
    return;
  }
  uint8_t bits = 0;
  for (uint8_t i = 0; i < N_AXES; ++i) {
    mv.err[i] += (int32_t)mv.delta[i];
    if (mv.err[i] >= (int32_t)mv.total) {
      mv.err[i] -= (int32_t)mv.total;
      bits |= STEP_BIT(i);
      pos[i] += mv.dir[i];
    }
  }
  STEP_PORT |= bits;
  if (++mv.done >= mv.total) mv.active = false;
}

static void push_sample(uint16_t adc) {
  uint8_t next = (ring_head + 1) & (SAMPLE_RING - 1);
  if (next == ring_tail) {
    ++samples_dropped;
    ++sample_seq;  // the host sees the gap in the sequence
    return;
  }
  volatile Sample& s = ring[ring_head];
  s.seq = sample_seq++;
  s.t_us = micros();
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { s.z = pos[AXIS_Z]; }  // the step ISR may preempt us
  s.adc = adc;
  ring_head = next;
}

ISR(TIMER3_COMPA_vect) {
  uint16_t adc = ADC;
  ADCSRA |= (1 << ADSC);  // next conversion, read on the next tick
  adc_latest = adc;
  ++now_ms;
  sei();  // let the step ISR in; this one is not re-entered (1 ms period)

  // The sample is recorded first, so the one that trips a limit is in the stream.
  switch (probe_phase) {
    case P_TARE:
      tare_sum += adc;
      if (++tare_n >= TARE_SAMPLES) {
        tare = (uint16_t)((tare_sum + TARE_SAMPLES / 2) / TARE_SAMPLES);
        tared = true;
        probe_phase = P_DESCENT;  // loop() starts the move
      }
      break;
    case P_DESCENT:
      push_sample(adc);
      if (adc > tare && (uint16_t)(adc - tare) >= probe_threshold_counts) {
        halt_now();
        probe_reason = R_THRESHOLD;
        probe_stop_seq = sample_seq - 1;
        probe_phase = P_DWELL;
      }
      break;
    case P_DWELL:
      push_sample(adc);
      if (dwell_left_ms == 0)
        probe_phase = P_DONE;
      else
        --dwell_left_ms;
      break;
    default:
      break;
  }

  if (estop_pin_active()) raise_alarm(safety::A_ESTOP_PIN);
  if (LIMIT_PIN & LIMIT_MASK & (uint8_t)~homing_mask) raise_alarm(safety::A_HARD_LIMIT);
  // The lower of the probe's tare and the calibrated zero: a preloaded tare cannot
  // push the limit out of reach. A railed ADC (saturated or open sensor) trips as well.
  uint16_t offset = (uint16_t)cfg.v[settings::FORCE_OFFSET];
  uint16_t reference = (tared && tare < offset) ? tare : offset;
  bool over = adc >= 1020 || (adc > reference && (uint16_t)(adc - reference) >= force_limit_counts);
  if (busy && over && !mv.relieving) raise_alarm(safety::A_FORCE_LIMIT);
  uint32_t last_rx;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { last_rx = last_rx_ms; }
  if (busy && safety::heartbeat_expired(now_ms, last_rx, (uint32_t)cfg.v[settings::HEARTBEAT_MS]))
    raise_alarm(safety::A_HEARTBEAT);

  if (mv.active) {
    uint32_t done;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { done = mv.done; }
    uint32_t v = planner::update(&prof, done);
    uint32_t q = planner::rate_q16(v, STEP_TICK_HZ);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { mv.rate_q16 = q; }
  }
}

// ---------------------------------------------------------------- helpers
static float steps_per_mm(uint8_t axis) { return cfg.v[settings::STEPS_X + axis]; }

static int32_t position_steps(uint8_t axis) {
  int32_t p;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { p = pos[axis]; }
  return p;
}

static float position_mm(uint8_t axis) { return position_steps(axis) / steps_per_mm(axis); }

// The position in µm, rounded half away from zero (as the float printing it replaces).
static int32_t position_um(uint8_t axis) {
  return lroundf((float)position_steps(axis) * (1000.0f / steps_per_mm(axis)));
}

static void reply_ok(int32_t seq) {
  Serial.print(F("ok N"));
  Serial.println(seq);
}

static void reply_error(int32_t seq, uint8_t code) {
  Serial.print(F("error:"));
  Serial.print(code);
  if (seq >= 0) {
    Serial.print(F(" N"));
    Serial.print(seq);
  } else {
    Serial.print(F(" N?"));
  }
  Serial.print(' ');
  Serial.println(proto::error_text(code));
}

static char* append(char* p, const char* s) {
  while (*s) *p++ = *s++;
  return p;
}

static char* append_P(char* p, const char* flash) {
  for (char c; (c = (char)pgm_read_byte(flash)) != 0; ++flash) *p++ = c;
  return p;
}

static void report_status() {
  const char* state = "Idle";
  if (safe.alarm != safety::A_NONE) state = "Alarm";
  else if (homing) state = "Home";
  else if (probe_phase != P_OFF) state = "Probe";
  else if (mv.active && prof.hold) state = "Hold";
  else if (busy) state = "Run";
  // One buffer, one write: the report costs a fraction of a sample period.
  char line[80];
  char* p = line;
  *p++ = '<';
  p = append(p, state);
  p = append_P(p, PSTR("|MPos:"));
  for (uint8_t i = 0; i < N_AXES; ++i) {
    p = proto::format_fixed3(p, position_um(i));
    if (i < 2) *p++ = ',';
  }
  uint16_t adc;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { adc = adc_latest; }
  p = append_P(p, PSTR("|F:"));
  p = proto::format_uint(p, adc);
  p = append_P(p, PSTR("|H:"));
  *p++ = safe.homed ? '1' : '0';
  p = append_P(p, PSTR("|A:"));
  p = proto::format_uint(p, safe.alarm);
  p = append_P(p, PSTR(">\r\n"));
  Serial.write((const uint8_t*)line, (size_t)(p - line));
}

// ---------------------------------------------------------------- commands
enum Kind : uint8_t { K_NONE, K_MOVE, K_HOME, K_PROBE, K_RELIEVE };
struct Running {
  Kind kind;
  int32_t seq;
  uint8_t axis_index;  // homing: index into HOME_ORDER
  uint8_t phase;       // homing phase
  bool move_started;
};
static Running cur = {K_NONE, -1, 0, 0, false};
static float probe_floor_mm = 0;   // the descent's lowest point, mm
static float probe_feed_mm_s = 0;

// Start a straight move to target (steps). rate/accel limits in steps/s, steps/s^2
// per axis are applied to the dominant axis. Returns false for a zero-length move, or when
// an alarm came first (a latched one too, unless `in_alarm`: RELIEVE lifts in alarm).
static bool start_move(const int32_t* target, float feed_mm_s, uint8_t stop_on_limit,
                       bool in_alarm = false) {
  uint32_t delta[N_AXES], rate[N_AXES], accel[N_AXES];
  int8_t dir[N_AXES];
  uint32_t total = 0;
  float path2 = 0;
  for (uint8_t i = 0; i < N_AXES; ++i) {
    int32_t d = target[i] - position_steps(i);
    dir[i] = d >= 0 ? 1 : -1;
    delta[i] = (uint32_t)(d >= 0 ? d : -d);
    if (delta[i] > total) total = delta[i];
    float mm = delta[i] / steps_per_mm(i);
    path2 += mm * mm;
    rate[i] = (uint32_t)(cfg.v[settings::RATE_X + i] * steps_per_mm(i));
    accel[i] = (uint32_t)(cfg.v[settings::ACCEL_X + i] * steps_per_mm(i));
  }
  if (total == 0) return false;
  uint32_t v = planner::limit_dominant(delta, rate, N_AXES, total);
  if (feed_mm_s > 0) {
    // In float until it is known to be below v: a huge feed must not wrap a uint32_t.
    float v_feed = feed_mm_s * (float)total / sqrtf(path2);
    if (v_feed < (float)v) v = (uint32_t)v_feed;
  }
  if (v > STEP_TICK_HZ / 2) v = STEP_TICK_HZ / 2;
  if (v < 1) v = 1;
  uint32_t a = planner::limit_dominant(delta, accel, N_AXES, total);
  planner::Profile next;
  planner::start(&next, total, v, a, SAMPLE_TICK_HZ);
  uint32_t first_rate = planner::rate_q16(next.v, STEP_TICK_HZ);
  bool relieving = dir[AXIS_Z] > 0 && delta[AXIS_X] == 0 && delta[AXIS_Y] == 0;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {  // PORTA is shared with the step ISR
    for (uint8_t i = 0; i < N_AXES; ++i) {
      if (dir[i] > 0)
        STEP_PORT |= DIR_BIT(i);
      else
        STEP_PORT &= ~DIR_BIT(i);
    }
  }
  delayMicroseconds(10);  // TB6600 direction set-up time
  bool started = false;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    // An alarm raised since the command was accepted wins: nothing starts.
    if (isr_alarm != safety::A_NONE || (safe.alarm != safety::A_NONE && !in_alarm)) return false;
    if (cur.kind == K_PROBE && probe_phase != P_DESCENT) return false;
    prof = next;
    mv.relieving = relieving;
    for (uint8_t i = 0; i < N_AXES; ++i) {
      mv.dir[i] = dir[i];
      mv.delta[i] = delta[i];
      mv.err[i] = (int32_t)(total / 2);
    }
    mv.total = total;
    mv.done = 0;
    mv.acc = 0;
    mv.limit_hit = false;
    mv.stop_on_limit = stop_on_limit;
    mv.rate_q16 = first_rate;
    drivers_enable(true);
    mv.active = true;
    started = true;
  }
  return started;
}

static bool start_axis_move(uint8_t axis, float distance_mm, float feed, uint8_t stop_on_limit,
                            bool in_alarm = false) {
  int32_t target[N_AXES];
  for (uint8_t i = 0; i < N_AXES; ++i) target[i] = position_steps(i);
  target[axis] += (int32_t)lroundf(distance_mm * steps_per_mm(axis));
  return start_move(target, feed, stop_on_limit, in_alarm);
}

// The fastest feed a MOVE may ask for: the highest axis rate setting, mm/s.
static float fastest_rate_mm_s() {
  float fastest = 0;
  for (uint8_t i = 0; i < N_AXES; ++i)
    if (cfg.v[settings::RATE_X + i] > fastest) fastest = cfg.v[settings::RATE_X + i];
  return fastest;
}

static bool within_soft_limits(const float* mm) {
  const float lo[N_AXES] = {SOFT_MARGIN_MM, SOFT_MARGIN_MM, 0.0f};
  const float hi[N_AXES] = {cfg.v[settings::TRAVEL_X], cfg.v[settings::TRAVEL_Y],
                            cfg.v[settings::TRAVEL_Z] - SOFT_MARGIN_MM};
  for (uint8_t i = 0; i < N_AXES; ++i)
    if (!(mm[i] >= lo[i] && mm[i] <= hi[i])) return false;
  return true;
}

static const uint8_t HOME_ORDER[N_AXES] = {AXIS_Z, AXIS_X, AXIS_Y};
enum HomePhase : uint8_t { H_SEEK, H_PULLOFF, H_APPROACH, H_PULLOFF2 };

static uint8_t alarm_before_home = safety::A_NONE;

static void finish(uint8_t error) {
  if (error != proto::E_NONE) {
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { halt_now(); }
    if (cur.kind == K_HOME && safe.alarm == safety::A_NONE && alarm_before_home != safety::A_NONE)
      safe.alarm = alarm_before_home;  // a failed HOME does not clear the alarm
  }
  alarm_before_home = safety::A_NONE;
  if (error == proto::E_NONE)
    reply_ok(cur.seq);
  else
    reply_error(cur.seq, error);
  cur.kind = K_NONE;
  busy = false;
  homing = false;
  homing_mask = 0;
}

static int8_t homing_sign(uint8_t axis) { return axis == AXIS_Z ? 1 : -1; }

static void home_start_phase() {
  uint8_t axis = HOME_ORDER[cur.axis_index];
  homing_mask = LIMIT_BIT(axis);
  int8_t toward = homing_sign(axis);
  float travel = cfg.v[settings::TRAVEL_X + axis];
  float pulloff = cfg.v[settings::HOME_PULLOFF];
  switch (cur.phase) {
    case H_SEEK:
      start_axis_move(axis, toward * travel * 1.5f, cfg.v[settings::HOME_FEED], LIMIT_BIT(axis));
      break;
    case H_PULLOFF:
    case H_PULLOFF2:
      start_axis_move(axis, -toward * pulloff, cfg.v[settings::HOME_FEED], 0);
      break;
    case H_APPROACH:
      start_axis_move(axis, toward * pulloff * 2.0f, cfg.v[settings::HOME_SLOW], LIMIT_BIT(axis));
      break;
  }
}

static void home_step() {
  if (mv.active) return;
  uint8_t axis = HOME_ORDER[cur.axis_index];
  if ((cur.phase == H_SEEK || cur.phase == H_APPROACH) && !mv.limit_hit) {
    finish(proto::E_HOMING_FAILED);
    return;
  }
  if (cur.phase == H_APPROACH) {
    // The switch is the end of the travel: 0 for X and Y, travel_z for Z.
    float at = axis == AXIS_Z ? cfg.v[settings::TRAVEL_Z] : 0.0f;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { pos[axis] = (int32_t)lroundf(at * steps_per_mm(axis)); }
  }
  if (cur.phase == H_PULLOFF2) {
    if (++cur.axis_index >= N_AXES) {
      homing = false;
      safety::homed_ok(&safe);
      finish(proto::E_NONE);
      return;
    }
    cur.phase = H_SEEK;
  } else {
    cur.phase++;
  }
  home_start_phase();
}

// ---------------------------------------------------------------- relief
// RELIEVE lifts the tool straight up at home_slow, in any state (a latched alarm too):
// first until the force is back below the contact threshold, then one pull-off more.
// It never moves down or sideways, so the force can only fall while it runs; the top
// switch ends it (not as a hard-limit alarm), and a homed stage stops at its soft top.
enum ReliefPhase : uint8_t { RL_LIFT, RL_CLEAR };

static bool tool_unloaded() {
  uint16_t adc;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { adc = adc_latest; }
  uint16_t offset = (uint16_t)cfg.v[settings::FORCE_OFFSET];
  uint16_t reference = (tared && tare < offset) ? tare : offset;
  float contact = ceilf(cfg.v[settings::CONTACT_THRESHOLD] / cfg.v[settings::FORCE_N_PER_COUNT]);
  return adc < 1020 && (adc <= reference || (float)(adc - reference) < contact);
}

// How far Z may still rise, mm: to the soft top once homed, else up to the switch.
static float relief_room_mm() {
  float travel = cfg.v[settings::TRAVEL_Z];
  if (!safe.homed) return travel * 1.5f;
  return travel - SOFT_MARGIN_MM - position_mm(AXIS_Z);
}

static bool relief_lift(float distance_mm) {
  if (distance_mm <= 0) return false;
  return start_axis_move(AXIS_Z, distance_mm, cfg.v[settings::HOME_SLOW], LIMIT_BIT(AXIS_Z), true);
}

static void relieve_step() {
  if (cur.phase == RL_LIFT && (!mv.active || tool_unloaded())) {
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { halt_now(); }
    cur.phase = RL_CLEAR;
    float room = relief_room_mm();
    float pulloff = cfg.v[settings::HOME_PULLOFF];
    if (mv.limit_hit || !relief_lift(pulloff < room ? pulloff : room)) finish(proto::E_NONE);
    return;
  }
  if (!mv.active) finish(proto::E_NONE);  // the pull-off is done, or the top was reached
}

static void report_alarm();

static void probe_step() {
  // The descent's move is started by loop() once the tare is in; until then the idle
  // motor must not read as "the floor was reached". The timer ISR ends the tare
  // (P_TARE -> P_DESCENT) at any moment, so the phase is read once: reading it twice
  // let a tare that ended in between pass for a descent that had already stopped.
  uint8_t phase = probe_phase;
  if (phase == P_TARE || (phase == P_DESCENT && !cur.move_started)) return;
  if (phase == P_DESCENT && !mv.active) {
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
      if (probe_phase == P_DESCENT) {  // the floor was reached: depth or soft limit
        probe_reason = cur.phase;
        probe_stop_seq = sample_seq - 1;
        probe_phase = P_DWELL;
      }
    }
  }
  if (probe_phase != P_DONE || ring_tail != ring_head) return;
  // An alarm that ended the descent may have been raised after this pass's
  // report_alarm(): latch and report it now, so that it reaches the host before the
  // probe's reply and every later status report carries it.
  report_alarm();
  char z[16];
  proto::format_fixed3(z, position_um(AXIS_Z));
  Serial.print(F("[PRB z="));
  Serial.print(z);
  Serial.print(F(" reason="));
  Serial.print(REASONS[probe_reason]);
  Serial.print(F(" n="));
  Serial.print(samples_sent);
  Serial.print(F(" tare="));
  Serial.print(tare);
  Serial.print(F(" stop="));
  Serial.print(probe_stop_seq);
  Serial.println(']');
  uint8_t reason = probe_reason;
  probe_phase = P_OFF;
  bool alarmed = isr_alarm != safety::A_NONE || safe.alarm != safety::A_NONE;
  finish(reason == R_FORCE || alarmed ? proto::E_ALARM : proto::E_NONE);
}

static bool number_args(const Command& c, uint8_t first, uint8_t n, float* out) {
  for (uint8_t i = 0; i < n; ++i)
    if (!proto::parse_number(c.args[first + i], &out[i])) return false;
  return true;
}

static void run_command(const Command& c) {
  bool motion = strcmp(c.name, "MOVE") == 0 || strcmp(c.name, "HOME") == 0 ||
                strcmp(c.name, "PROBE") == 0 || strcmp(c.name, "RETRACT") == 0 ||
                strcmp(c.name, "RELIEVE") == 0;
  if (motion && cur.kind != K_NONE) return reply_error(c.seq, proto::E_BUSY);

  if (strcmp(c.name, "VER") == 0) {
    if (c.argc) return reply_error(c.seq, proto::E_SYNTAX);
    Serial.print(F("[VER bench " FIRMWARE_VERSION " proto "));
    Serial.print(PROTOCOL_VERSION);
    Serial.println(']');
    return reply_ok(c.seq);
  }
  if (strcmp(c.name, "UNLOCK") == 0) {
    uint8_t e = safety::unlock(&safe, estop_pin_active());
    return e ? reply_error(c.seq, e) : reply_ok(c.seq);
  }
  if (strcmp(c.name, "SETTINGS") == 0) {
    for (uint8_t i = 0; i < settings::COUNT; ++i) {
      Serial.print(F("[SET "));
      Serial.print(settings::info(i).name);
      Serial.print('=');
      Serial.print(cfg.v[i], 6);
      Serial.println(']');
    }
    return reply_ok(c.seq);
  }
  if (strcmp(c.name, "SET") == 0 || strcmp(c.name, "DEFAULTS") == 0) {
    if (cur.kind != K_NONE) return reply_error(c.seq, proto::E_BUSY);
    if (c.name[0] == 'D') {
      settings::defaults(&cfg);
      safe.homed = false;
    } else {
      if (c.argc != 2) return reply_error(c.seq, proto::E_SYNTAX);
      int index = settings::find(c.args[0]);
      if (index < 0) return reply_error(c.seq, proto::E_UNKNOWN_SETTING);
      float value;
      if (!proto::parse_number(c.args[1], &value) || !settings::set(&cfg, (uint8_t)index, value))
        return reply_error(c.seq, proto::E_BAD_VALUE);
      // New steps/mm or travel change what positions mean: home again before moving.
      if (index <= settings::TRAVEL_Z && (index < settings::RATE_X || index >= settings::TRAVEL_X))
        safe.homed = false;
    }
    settings::Stored stored;
    settings::encode(&cfg, &stored);
    eeprom_update_block(&stored, (void*)0, sizeof(stored));
    uint16_t limit = (uint16_t)(cfg.v[settings::FORCE_LIMIT] / cfg.v[settings::FORCE_N_PER_COUNT]);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { force_limit_counts = limit; }
    return reply_ok(c.seq);
  }
  if (!motion) return reply_error(c.seq, proto::E_SYNTAX);

  if (strcmp(c.name, "RELIEVE") == 0) {
    if (c.argc) return reply_error(c.seq, proto::E_SYNTAX);
    if (estop_pin_active()) return reply_error(c.seq, proto::E_ESTOP_ACTIVE);
    cur = {K_RELIEVE, c.seq, 0, RL_LIFT, true};
    mv.relieving = true;  // before `busy`: the force limit stays off while it only lifts
    busy = true;
    homing_mask = LIMIT_BIT(AXIS_Z);  // the top switch ends the lift
    if (!relief_lift(relief_room_mm())) {  // already at the top (or a new alarm came first)
      cur.phase = RL_CLEAR;
      finish(isr_alarm != safety::A_NONE ? proto::E_ALARM : proto::E_NONE);
    }
    return;
  }

  if (strcmp(c.name, "HOME") == 0) {
    if (c.argc) return reply_error(c.seq, proto::E_SYNTAX);
    if (estop_pin_active()) return reply_error(c.seq, proto::E_ESTOP_ACTIVE);
    // Homing is allowed in alarm; the alarm is set aside and cleared only on success.
    alarm_before_home = safe.alarm;
    safe.alarm = safety::A_NONE;
    safe.homed = false;
    cur = {K_HOME, c.seq, 0, H_SEEK, false};
    // Homing starts with Z seeking its top switch, a pure lift-off: marked as one before
    // `busy` arms the force limit, so HOME lifts a tool left pressing into the sample
    // after a force-limit stop (start_move keeps it so for the Z seek, and clears it
    // for the phases that move down or sideways).
    mv.relieving = true;
    busy = true;
    homing = true;
    home_start_phase();
    return;
  }
  uint8_t e = safety::motion_error(&safe, true);
  if (e) return reply_error(c.seq, e);

  if (strcmp(c.name, "MOVE") == 0 || strcmp(c.name, "RETRACT") == 0) {
    float mm[N_AXES] = {position_mm(0), position_mm(1), position_mm(2)};
    float feed = 0;
    if (c.name[0] == 'M') {
      if (c.argc < 3 || c.argc > 4) return reply_error(c.seq, proto::E_SYNTAX);
      if (!number_args(c, 0, 3, mm)) return reply_error(c.seq, proto::E_BAD_VALUE);
      if (c.argc == 4 &&
          (!proto::parse_number(c.args[3], &feed) || !(feed > 0 && feed <= fastest_rate_mm_s())))
        return reply_error(c.seq, proto::E_BAD_VALUE);
    } else {
      if (c.argc > 1) return reply_error(c.seq, proto::E_SYNTAX);
      mm[AXIS_Z] = cfg.v[settings::TRAVEL_Z] - cfg.v[settings::HOME_PULLOFF];
      if (c.argc == 1 && !proto::parse_number(c.args[0], &mm[AXIS_Z]))
        return reply_error(c.seq, proto::E_BAD_VALUE);
      if (mm[AXIS_Z] < position_mm(AXIS_Z))
        return reply_error(c.seq, proto::E_BAD_VALUE);  // RETRACT never moves down
    }
    if (!within_soft_limits(mm)) return reply_error(c.seq, proto::E_SOFT_LIMIT);
    int32_t target[N_AXES];
    for (uint8_t i = 0; i < N_AXES; ++i) target[i] = (int32_t)lroundf(mm[i] * steps_per_mm(i));
    cur = {K_MOVE, c.seq, 0, 0, true};
    // Set before `busy` arms the force limit: a pure lift-off may relieve an overload.
    mv.relieving = target[AXIS_Z] > position_steps(AXIS_Z) && target[AXIS_X] == position_steps(AXIS_X) &&
                   target[AXIS_Y] == position_steps(AXIS_Y);
    busy = true;
    if (!start_move(target, feed, 0))  // already there, or an alarm came first
      finish(isr_alarm != safety::A_NONE || safe.alarm != safety::A_NONE ? proto::E_ALARM
                                                                         : proto::E_NONE);
    return;
  }

  // PROBE feed threshold depth [dwell_s]
  if (c.argc < 3 || c.argc > 4) return reply_error(c.seq, proto::E_SYNTAX);
  float a[4] = {0, 0, 0, 0};
  if (!number_args(c, 0, c.argc, a)) return reply_error(c.seq, proto::E_BAD_VALUE);
  float feed = a[0], threshold = a[1], depth = a[2], dwell = a[3];
  // Compared in ADC counts, as the descent compares them: a threshold below the stored
  // contact_threshold would let the sensor's noise stop the descent in the air.
  float npc = cfg.v[settings::FORCE_N_PER_COUNT];
  bool below_floor = ceilf(threshold / npc) < ceilf(cfg.v[settings::CONTACT_THRESHOLD] / npc);
  if (!(feed > 0 && feed <= cfg.v[settings::RATE_Z]) || !(threshold > 0) || below_floor ||
      !(threshold < cfg.v[settings::FORCE_LIMIT]) || !(depth > 0 && depth <= cfg.v[settings::TRAVEL_Z]) ||
      !(dwell >= 0 && dwell <= 10))
    return reply_error(c.seq, proto::E_BAD_VALUE);
  float floor_mm = position_mm(AXIS_Z) - depth;
  uint8_t floor_reason = R_DEPTH;
  if (floor_mm < 0) {
    floor_mm = 0;
    floor_reason = R_SOFT;
  }
  cur = {K_PROBE, c.seq, 0, floor_reason, false};
  mv.relieving = false;
  busy = true;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    probe_threshold_counts = (uint16_t)ceilf(threshold / cfg.v[settings::FORCE_N_PER_COUNT]);
    dwell_left_ms = (uint16_t)(dwell * 1000.0f);
    probe_reason = R_NONE;
    tare_sum = 0;
    tare_n = 0;
    sample_seq = 0;
    samples_sent = 0;
    ring_head = ring_tail = 0;
    probe_phase = P_TARE;
  }
  // The descent starts in loop() once the tare is in.
  probe_floor_mm = floor_mm;
  probe_feed_mm_s = feed;
}

// ---------------------------------------------------------------- main

// Several ? that arrive together (a host that stalled and caught up) get one report, as
// each report costs sample-stream time.
static bool status_requested = false;

static void answer_status_request() {
  if (!status_requested) return;
  status_requested = false;
  report_alarm();  // a status report never shows an alarm older than itself as clear
  report_status();
}

static void handle_realtime(uint8_t b) {
  switch (b) {
    case proto::RT_STATUS:
      status_requested = true;  // answered once for all the ? read in this pass
      break;
    case proto::RT_HOLD:
      if (probe_phase != P_OFF) {
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
          halt_now();
          probe_reason = R_ABORTED;
          if (probe_phase == P_DESCENT) probe_stop_seq = sample_seq - 1;
          probe_phase = P_DONE;
        }
      } else {
        prof.hold = true;
      }
      break;
    case proto::RT_RESUME:
      prof.hold = false;
      break;
    case proto::RT_ESTOP:
      ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { raise_alarm(safety::A_HOST_ESTOP); }
      report_alarm();
      break;
  }
}

static void handle_line(const char* line) {
  answer_status_request();  // a ? sent before this line is answered before it runs
  report_alarm();  // an alarm raised since the last pass is latched before this line runs
  Command c;
  uint8_t e = proto::parse_line(line, &c);
  if (e) return reply_error(c.seq, e);
  run_command(c);
}

static void drain_samples() {
  // Fixed-width hex keeps formatting cheap (32-bit decimal division is slow on AVR).
  for (uint8_t k = 0; k < 4 && ring_tail != ring_head; ++k) {
    Sample s;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
      volatile Sample& r = ring[ring_tail];
      s.seq = r.seq;
      s.t_us = r.t_us;
      s.z = r.z;
      s.adc = r.adc;
      ring_tail = (ring_tail + 1) & (SAMPLE_RING - 1);
    }
    char line[32];
    char* p = line;
    *p++ = 'S';
    *p++ = ' ';
    p = proto::format_hex(p, s.seq, 4);
    *p++ = ' ';
    p = proto::format_hex(p, s.t_us, 8);
    *p++ = ' ';
    p = proto::format_hex(p, (uint32_t)s.z & 0xFFFFFFUL, 6);
    *p++ = ' ';
    p = proto::format_hex(p, s.adc, 3);
    *p++ = '\n';
    Serial.write((const uint8_t*)line, (size_t)(p - line));
    ++samples_sent;
  }
}

static void report_alarm() {
  uint8_t code;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    code = isr_alarm;
    isr_alarm = safety::A_NONE;
  }
  if (code == safety::A_NONE) return;
  if (safety::latch(&safe, code)) {
    Serial.print(F("ALARM:"));
    Serial.print(code);
    Serial.print(' ');
    Serial.println(safety::alarm_text(code));
  }
  if (cur.kind == K_MOVE || cur.kind == K_HOME || cur.kind == K_RELIEVE) finish(proto::E_ALARM);
  // a probe ends with its [PRB] line and reply, from probe_step
}

static void setup_timers() {
  // Timer1: CTC at STEP_TICK_HZ, no prescaler.
  TCCR1A = 0;
  TCCR1B = (1 << WGM12) | (1 << CS10);
  OCR1A = (uint16_t)(F_CPU / STEP_TICK_HZ - 1);
  TIMSK1 = (1 << OCIE1A);
  // Timer3: CTC at SAMPLE_TICK_HZ, prescaler 8.
  TCCR3A = 0;
  TCCR3B = (1 << WGM32) | (1 << CS31);
  OCR3A = (uint16_t)(F_CPU / 8 / SAMPLE_TICK_HZ - 1);
  TIMSK3 = (1 << OCIE3A);
}

void setup() {
  STEP_DDR |= STEP_BIT(0) | STEP_BIT(1) | STEP_BIT(2) | DIR_BIT(0) | DIR_BIT(1) | DIR_BIT(2) |
              ENABLE_BIT;
  drivers_enable(false);
  LIMIT_DDR &= ~LIMIT_MASK;
  LIMIT_PORT |= LIMIT_MASK;  // pull-ups
  ESTOP_DDR &= ~ESTOP_BIT;
  ESTOP_PORT |= ESTOP_BIT;

  Serial.begin(SERIAL_BAUD);
  settings::Stored stored;
  eeprom_read_block(&stored, (const void*)0, sizeof(stored));
  bool loaded = settings::decode(&stored, &cfg);
  if (!loaded) {
    settings::defaults(&cfg);
    settings::encode(&cfg, &stored);
    eeprom_update_block(&stored, (void*)0, sizeof(stored));
  }
  force_limit_counts = (uint16_t)(cfg.v[settings::FORCE_LIMIT] / cfg.v[settings::FORCE_N_PER_COUNT]);

  ADMUX = (1 << REFS0) | FORCE_ADC_CHANNEL;  // AVCC reference, ratiometric with the bridge
  ADCSRB = 0;
  ADCSRA = (1 << ADEN) | (1 << ADPS2) | (1 << ADPS1) | (1 << ADPS0);
  ADCSRA |= (1 << ADSC);
  setup_timers();

  // A reset (the watchdog, a power dip) cuts off the line being sent: end it, so the
  // banner is a line of its own and the host can tell that the bench rebooted.
  Serial.println();
  Serial.println(F("[MSG:bench " FIRMWARE_VERSION " ready]"));
  if (!loaded) Serial.println(F("[MSG:settings reset to defaults]"));
  if (mcusr_at_boot & (1 << WDRF)) {
    safety::latch(&safe, safety::A_WATCHDOG);
    Serial.println(F("ALARM:6 watchdog"));
  }
  wdt_enable(WDTO_1S);
}

void loop() {
  wdt_reset();
  for (uint8_t budget = 64; budget > 0 && Serial.available() > 0; --budget) {
    uint8_t b = (uint8_t)Serial.read();
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { last_rx_ms = now_ms; }
    switch (reader.feed(b)) {
      case proto::LineReader::REALTIME:
        handle_realtime(reader.realtime());
        break;
      case proto::LineReader::LINE:
        handle_line(reader.line());
        break;
      case proto::LineReader::OVERFLOW:
        reply_error(-1, proto::E_OVERFLOW);
        break;
      default:
        break;
    }
  }
  answer_status_request();
  report_alarm();
  drain_samples();
  switch (cur.kind) {
    case K_MOVE:
      if (!mv.active && isr_alarm == safety::A_NONE && safe.alarm == safety::A_NONE) finish(proto::E_NONE);
      break;
    case K_HOME:
      if (safe.alarm == safety::A_NONE && isr_alarm == safety::A_NONE) home_step();
      break;
    case K_RELIEVE:
      if (isr_alarm == safety::A_NONE) relieve_step();
      break;
    case K_PROBE:
      if (probe_phase == P_DESCENT && !cur.move_started) {
        int32_t target[N_AXES] = {position_steps(0), position_steps(1),
                                  (int32_t)lroundf(probe_floor_mm * steps_per_mm(AXIS_Z))};
        cur.move_started = true;
        if (!start_move(target, probe_feed_mm_s, 0)) {
          ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
            if (probe_phase == P_DESCENT) {  // already at the floor (an alarm ends it otherwise)
              probe_reason = cur.phase;
              probe_stop_seq = sample_seq - 1;
              probe_phase = P_DWELL;
            }
          }
        }
      }
      probe_step();
      break;
    default:
      break;
  }
}
