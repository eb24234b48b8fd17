// Host unit tests of the firmware logic (parser, planner, safety, settings).
// Built with g++ by `make host-test`; prints "N passed, N failed".
#include <math.h>
#include <stdio.h>
#include <string.h>

#include <algorithm>

#include "planner.h"
#include "protocol.h"
#include "safety.h"
#include "settings.h"

static int passed = 0, failed = 0;
#define CHECK(cond)                                                      \
  do {                                                                   \
    if (cond) {                                                          \
      ++passed;                                                          \
    } else {                                                             \
      ++failed;                                                          \
      printf("FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond);             \
    }                                                                    \
  } while (0)

static void framed(const char* body, char* out) {
  sprintf(out, "%s*%08lX", body, (unsigned long)proto::crc32(body, strlen(body)));
}

// The frame check computed the slow way (bit by bit), to hold the table version to.
static uint32_t reference_crc32(const char* s, size_t n) {
  uint32_t crc = 0xFFFFFFFFUL;
  for (size_t i = 0; i < n; ++i) {
    crc ^= (uint8_t)s[i];
    for (int b = 0; b < 8; ++b) crc = (crc & 1) ? (crc >> 1) ^ 0xEDB88320UL : crc >> 1;
  }
  return ~crc;
}

// xorshift32: the fuzz cases are the same on every run.
static uint32_t rng_state = 2463534242UL;
static uint32_t next_random() {
  rng_state ^= rng_state << 13;
  rng_state ^= rng_state >> 17;
  rng_state ^= rng_state << 5;
  return rng_state;
}

static void test_checksum_and_parse() {
  char line[128];
  CHECK(proto::crc32("123456789", 9) == 0xCBF43926UL);  // the CRC-32 check value
  CHECK(proto::crc32("", 0) == 0);
  framed("N1 VER", line);
  CHECK(strcmp(line, "N1 VER*D8B92D2D") == 0);  // the PROTOCOL.md transcript
  proto::Command c;
  CHECK(proto::parse_line(line, &c) == proto::E_NONE);
  CHECK(c.seq == 1 && strcmp(c.name, "VER") == 0 && c.argc == 0);

  framed("N42 MOVE 10 20.5 -3", line);
  CHECK(proto::parse_line(line, &c) == proto::E_NONE);
  CHECK(c.seq == 42 && c.argc == 3 && strcmp(c.args[1], "20.5") == 0);

  CHECK(proto::parse_line("N2 MOVE 10 10 50*00000000", &c) == proto::E_CHECKSUM);
  CHECK(c.seq == 2);  // echoed even though the checksum is wrong
  CHECK(proto::parse_line("N2 MOVE 10 10 50", &c) == proto::E_CHECKSUM);
  CHECK(proto::parse_line("N2 MOVE 10 10 50*af5a8d02", &c) == proto::E_CHECKSUM);  // upper case
  CHECK(proto::parse_line("N2 MOVE 10 10 50*AF5A8D02", &c) == proto::E_NONE);
  CHECK(proto::parse_line("N2 MOVE 10 10 50*AF5A8D0", &c) == proto::E_CHECKSUM);  // 7 digits
  // Two adjacent digits swapped: protocol 1's XOR let this one through and the stage
  // drove to a target nobody sent.
  framed("N675 MOVE 17.446 84.08 44.1", line);
  line[14] = '6';
  line[15] = '4';  // 17.446 -> 17.464
  CHECK(strncmp(line, "N675 MOVE 17.464 84.08 44.1*", 28) == 0);
  CHECK(proto::parse_line(line, &c) == proto::E_CHECKSUM);
  CHECK(proto::parse_line("garbage", &c) == proto::E_CHECKSUM && c.seq == -1);
  // a corrupted byte flips the checksum
  framed("N5 MOVE 20 30 60", line);
  line[8] = '9';
  CHECK(proto::parse_line(line, &c) == proto::E_CHECKSUM);
  framed("N8 jump", line);
  CHECK(proto::parse_line(line, &c) == proto::E_SYNTAX);
  framed("N8  HOME", line);
  CHECK(proto::parse_line(line, &c) == proto::E_SYNTAX);
  framed("N70000 HOME", line);
  CHECK(proto::parse_line(line, &c) == proto::E_SYNTAX);
  framed("N3 MOVE 1 2 3 4 5 6 7", line);
  CHECK(proto::parse_line(line, &c) == proto::E_SYNTAX);
}

static void test_numbers() {
  float v;
  CHECK(proto::parse_number("12.5", &v) && fabsf(v - 12.5f) < 1e-6f);
  CHECK(proto::parse_number("-0.25", &v) && fabsf(v + 0.25f) < 1e-6f);
  CHECK(proto::parse_number("7", &v) && v == 7.0f);
  CHECK(!proto::parse_number("1e3", &v));
  CHECK(!proto::parse_number("", &v));
  CHECK(!proto::parse_number("-", &v));
  CHECK(!proto::parse_number("1.2.3", &v));
  CHECK(!proto::parse_number("nan", &v));
  CHECK(proto::parse_number("999999.999999", &v));
  CHECK(!proto::parse_number("1000000", &v));  // seven digits before the point
  CHECK(!proto::parse_number("999999999999999", &v));  // the feed that crawled
  CHECK(!proto::parse_number("1.0000001", &v));
  CHECK(proto::parse_number(".5", &v) && fabsf(v - 0.5f) < 1e-6f);
  CHECK(!proto::parse_number("+1", &v));
}

// Every single-byte error, every pair of byte errors and every swap of two different
// adjacent bytes, in the longest frames the host sends: none passes the frame check.
static void test_frame_check_catches_byte_errors() {
  const char* bodies[] = {"N65535 MOVE 199.9999 199.9999 79.4999 31.2499",
                          "N12 PROBE 0.5 1.25 12.5 2", "N7 HOME"};
  char line[128];
  long undetected = 0, tried = 0;
  for (const char* body : bodies) {
    framed(body, line);
    size_t n = strlen(line);
    proto::Command c;
    CHECK(proto::parse_line(line, &c) == proto::E_NONE);
    char bad[128];
    for (size_t i = 0; i < n; ++i) {
      for (int e = 1; e < 256; ++e) {
        memcpy(bad, line, n + 1);
        bad[i] = (char)(bad[i] ^ e);
        if (bad[i] == 0) continue;  // a NUL ends the string: that is a shorter line
        ++tried;
        if (proto::parse_line(bad, &c) == proto::E_NONE) ++undetected;
      }
      if (i + 1 < n && line[i] != line[i + 1]) {
        memcpy(bad, line, n + 1);
        bad[i] = line[i + 1];
        bad[i + 1] = line[i];
        ++tried;
        if (proto::parse_line(bad, &c) == proto::E_NONE) ++undetected;
      }
    }
  }
  CHECK(tried > 10000);
  CHECK(undetected == 0);

  // Pairs of byte errors anywhere in any frame of up to 96 bytes (a body of up to 87
  // before "*" and the 8 check digits). The CRC is linear: an error's syndrome depends
  // only on its value and its distance from the end, and a pair goes unseen only if two
  // single errors at different distances have the same syndrome. So: all 87 x 255
  // syndromes distinct (and none 0) proves it for every body of up to 87 bytes.
  const size_t longest = LINE_MAX - 1 - CHECK_DIGITS;
  static char zeros[LINE_MAX], one[LINE_MAX];
  static uint32_t syndromes[LINE_MAX * 255];
  size_t k = 0;
  uint32_t base = reference_crc32(zeros, longest);
  for (size_t at = 0; at < longest; ++at) {
    for (int e = 1; e < 256; ++e) {
      memcpy(one, zeros, longest);
      one[at] = (char)e;
      syndromes[k++] = reference_crc32(one, longest) ^ base;
    }
  }
  std::sort(syndromes, syndromes + k);
  size_t zero_or_same = syndromes[0] == 0 ? 1 : 0;
  for (size_t i = 1; i < k; ++i)
    if (syndromes[i] == syndromes[i - 1]) ++zero_or_same;
  CHECK(k == longest * 255);
  CHECK(zero_or_same == 0);
}

// Random lines and damaged frames: the parser never reads out of bounds (the test is
// built with the address and undefined-behaviour sanitizers) and accepts nothing whose
// frame check, computed independently, does not match.
static void test_parser_fuzz() {
  char line[256];
  proto::Command c;
  int accepted_bad = 0, accepted_damaged = 0;
  char original[256] = "";
  const char* bodies[] = {"N1 MOVE 10 20 30", "N2 PROBE 1 1 5", "N3 HOME", "N4 RETRACT 70",
                          "N5 SET rate_x 20", "N6 RELIEVE"};
  for (int round = 0; round < 200000; ++round) {
    size_t n;
    if (round % 2 == 0) {  // random printable noise, with '*' and hex digits common
      n = next_random() % 120;
      const char alphabet[] = "N0123456789ABCDEF *.-MOVEPRB\x01\xff";
      for (size_t i = 0; i < n; ++i) line[i] = alphabet[next_random() % (sizeof(alphabet) - 1)];
      line[n] = 0;
      original[0] = 0;
    } else {  // a valid frame with one to four bytes damaged, dropped or duplicated
      framed(bodies[next_random() % 6], line);
      strcpy(original, line);
      n = strlen(line);
      int damage = 1 + (int)(next_random() % 4);
      for (int d = 0; d < damage && n > 2; ++d) {
        size_t at = next_random() % n;
        switch (next_random() % 3) {
          case 0: line[at] = (char)(1 + next_random() % 255); break;
          case 1: memmove(line + at, line + at + 1, n - at); --n; break;
          default: memmove(line + at + 1, line + at, n - at + 1); ++n; break;
        }
      }
      line[n] = 0;
      n = strlen(line);
    }
    if (proto::parse_line(line, &c) != proto::E_NONE) continue;
    if (original[0] && strcmp(line, original) != 0) ++accepted_damaged;
    const char* star = strrchr(line, '*');
    unsigned long sent = strtoul(star + 1, nullptr, 16);
    if (reference_crc32(line, (size_t)(star - line)) != sent) ++accepted_bad;
  }
  CHECK(accepted_bad == 0);
  CHECK(accepted_damaged == 0);  // a damaged frame that still checks: a 2^-32 chance
}

static void test_formatting() {
  char text[24];
  const int32_t values[] = {0, 5, -5, 999, 1000, 57498, -500, -1000, 200000, 2147483647, -2147483647};
  for (int32_t v : values) {
    char want[24];
    snprintf(want, sizeof want, "%s%ld.%03ld", v < 0 ? "-" : "", labs((long)v) / 1000,
             labs((long)v) % 1000);
    char* end = proto::format_fixed3(text, v);
    CHECK(strcmp(text, want) == 0 && end == text + strlen(want));
  }
  CHECK(strcmp(proto::format_fixed3(text, 57500) - 6, "57.500") == 0);
  const uint32_t plain[] = {0, 9, 10, 65535, 65536, 4294967295UL};
  for (uint32_t v : plain) {
    char want[24];
    snprintf(want, sizeof want, "%lu", (unsigned long)v);
    proto::format_uint(text, v);
    CHECK(strcmp(text, want) == 0);
  }
  memset(text, 0, sizeof text);
  CHECK(proto::format_hex(text, 0xABC, 3) == text + 3 && strcmp(text, "ABC") == 0);
  memset(text, 0, sizeof text);
  proto::format_hex(text, 0x12345678UL, 8);
  CHECK(strcmp(text, "12345678") == 0);
  memset(text, 0, sizeof text);
  proto::format_hex(text, 0xFFFFFFFFUL, 6);  // the low digits only (a 24-bit Z position)
  CHECK(strcmp(text, "FFFFFF") == 0);
}

static void test_line_reader() {
  proto::LineReader r;
  const char* text = "N1 V?ER*1E\r\n";
  int lines = 0, realtime = 0;
  for (const char* p = text; *p; ++p) {
    proto::LineReader::Event e = r.feed((uint8_t)*p);
    if (e == proto::LineReader::LINE) {
      ++lines;
      CHECK(strcmp(r.line(), "N1 VER*1E") == 0);  // '?' taken out, CR dropped
    }
    if (e == proto::LineReader::REALTIME) {
      ++realtime;
      CHECK(r.realtime() == '?');
    }
  }
  CHECK(lines == 1 && realtime == 1);
  CHECK(r.feed(0x18) == proto::LineReader::REALTIME);
  for (int i = 0; i < LINE_MAX + 10; ++i) r.feed('A');
  CHECK(r.feed('\n') == proto::LineReader::OVERFLOW);
  r.feed('B');
  CHECK(r.feed('\n') == proto::LineReader::LINE && strcmp(r.line(), "B") == 0);
}

// Run a profile to completion, counting steps like the step ISR does.
static uint32_t simulate(planner::Profile* p, uint32_t tick_hz, uint32_t step_hz, uint32_t* ticks,
                         uint32_t* peak) {
  uint32_t done = 0, acc = 0;
  uint32_t rate = planner::rate_q16(p->v, step_hz);
  *ticks = 0;
  *peak = 0;
  while (done < p->total && *ticks < 10000000) {
    for (uint32_t k = 0; k < step_hz / tick_hz && done < p->total; ++k) {
      acc += rate;
      if (acc >= 65536) {
        acc -= 65536;
        ++done;
      }
    }
    uint32_t v = planner::update(p, done);
    if (v > *peak) *peak = v;
    rate = planner::rate_q16(v, step_hz);
    ++*ticks;
  }
  return done;
}

static void test_planner() {
  planner::Profile p;
  uint32_t ticks, peak;
  // 100 mm on X at 25 mm/s, 200 mm/s^2, 320 steps/mm.
  planner::start(&p, 32000, 8000, 64000, 1000);
  CHECK(simulate(&p, 1000, 20000, &ticks, &peak) == 32000);
  CHECK(peak == 8000);
  // trapezoid time: d/v + v/a = 4 s + 0.125 s
  CHECK(ticks > 4000 && ticks < 4300);
  CHECK(p.v <= 2 * p.v_start);  // decelerated to about the start/stop rate at the end

  // A short move never reaches cruise (triangle).
  planner::start(&p, 800, 8000, 64000, 1000);
  CHECK(simulate(&p, 1000, 20000, &ticks, &peak) == 800);
  CHECK(peak < 8000);

  // Feed hold decelerates to zero and waits.
  planner::start(&p, 1000000, 8000, 64000, 1000);
  for (int i = 0; i < 200; ++i) planner::update(&p, 100);
  CHECK(p.v == 8000);
  p.hold = true;
  int n = 0;
  while (planner::update(&p, 200) > 0 && n < 1000) ++n;
  CHECK(p.v == 0 && n < 200);
  p.hold = false;
  CHECK(planner::update(&p, 200) > 0);

  // The interrupt-friendly arithmetic gives the division-based profile, step for step.
  bool same = true;
  const uint32_t accels[] = {1, 999, 64000, 160000};
  for (uint32_t accel : accels) {
    planner::start(&p, 5000, 8000, accel, 1000);
    uint32_t ref_v = p.v;
    for (uint32_t done = 0; done <= 5000 && same; done += 7) {
      uint32_t dv = accel / 1000 ? accel / 1000 : 1;
      uint32_t remaining = done >= 5000 ? 0 : 5000 - done;
      uint64_t decel = (uint64_t)ref_v * ref_v / (2ULL * accel);
      if (remaining <= decel + 1)
        ref_v = ref_v > p.v_start + dv ? ref_v - dv : p.v_start;
      else if (ref_v < 8000)
        ref_v = ref_v + dv < 8000 ? ref_v + dv : 8000;
      same = planner::update(&p, done) == ref_v;
    }
  }
  CHECK(same);
  bool exact = true;
  for (uint32_t v = 0; v < 70000 && exact; v += 13) {
    uint64_t q = ((uint64_t)v << 16) / 20000;
    exact = planner::rate_q16(v, 20000) == (q > 65536 ? 65536 : q);
  }
  CHECK(exact && planner::rate_q16(100000, 200000) == 32768);
  CHECK(planner::rate_q16(20000, 20000) == 65536);
  CHECK(planner::rate_q16(10000, 20000) == 32768);
  uint32_t delta[3] = {3200, 100, 0}, limit[3] = {8000, 8000, 4000};
  CHECK(planner::limit_dominant(delta, limit, 3, 3200) == 8000);
  uint32_t delta2[3] = {3200, 3200, 3200};
  CHECK(planner::limit_dominant(delta2, limit, 3, 3200) == 4000);  // Z is the slowest
}

static void test_safety() {
  safety::State s;
  CHECK(safety::motion_error(&s, true) == proto::E_NOT_HOMED);
  safety::homed_ok(&s);
  CHECK(safety::motion_error(&s, true) == proto::E_NONE);
  CHECK(safety::latch(&s, safety::A_FORCE_LIMIT));
  CHECK(s.homed);  // force limit keeps the position
  CHECK(safety::motion_error(&s, true) == proto::E_ALARM);
  CHECK(!safety::latch(&s, safety::A_HEARTBEAT));  // the first alarm stays reported
  CHECK(s.alarm == safety::A_FORCE_LIMIT);
  CHECK(safety::unlock(&s, false) == proto::E_NONE && s.alarm == safety::A_NONE);
  CHECK(safety::latch(&s, safety::A_ESTOP_PIN) && !s.homed);
  CHECK(safety::unlock(&s, true) == proto::E_ESTOP_ACTIVE && s.alarm == safety::A_ESTOP_PIN);
  CHECK(safety::unlock(&s, false) == proto::E_NONE);
  CHECK(safety::motion_error(&s, true) == proto::E_NOT_HOMED);
  CHECK(safety::heartbeat_expired(1000, 400, 500));
  CHECK(!safety::heartbeat_expired(1000, 600, 500));
  CHECK(!safety::heartbeat_expired(5, 0xFFFFFFF0u, 500));  // wraps
  CHECK(strcmp(safety::alarm_text(safety::A_WATCHDOG), "watchdog") == 0);
}

static void test_settings() {
  settings::Settings s;
  settings::defaults(&s);
  CHECK(s.v[settings::STEPS_X] == 320.0f && s.v[settings::STEPS_Z] == 400.0f);
  CHECK(settings::find("force_limit") == settings::FORCE_LIMIT);
  CHECK(settings::find("nope") == -1);
  CHECK(!settings::set(&s, settings::FORCE_LIMIT, 50.0f));
  CHECK(settings::set(&s, settings::FORCE_LIMIT, 3.0f) && s.v[settings::FORCE_LIMIT] == 3.0f);
  settings::Stored stored;
  settings::encode(&s, &stored);
  settings::Settings back;
  settings::defaults(&back);
  CHECK(settings::decode(&stored, &back) && back.v[settings::FORCE_LIMIT] == 3.0f);
  ((uint8_t*)&stored.s)[5] ^= 0x40;  // one flipped bit in EEPROM
  CHECK(!settings::decode(&stored, &back));
  memset(&stored, 0xFF, sizeof(stored));  // blank EEPROM
  CHECK(!settings::decode(&stored, &back));
  for (uint8_t i = 0; i < settings::COUNT; ++i) {
    const settings::Info& info = settings::info(i);
    CHECK(info.fallback >= info.min && info.fallback <= info.max);
  }
  // newtons per count matches the sensor chain: 5 V / 1024 / (0.036 V/N * 20)
  CHECK(fabsf(s.v[settings::FORCE_N_PER_COUNT] - 5.0f / 1024.0f / 0.72f) < 1e-5f);
}

int main() {
  test_checksum_and_parse();
  test_numbers();
  test_formatting();
  test_line_reader();
  test_frame_check_catches_byte_errors();
  test_parser_fuzz();
  test_planner();
  test_safety();
  test_settings();
  printf("%d passed, %d failed\n", passed, failed);
  return failed ? 1 : 0;
}
