// Line protocol: checksum, framing, tokenising and number parsing (pure; host-testable).
#pragma once
#include <stddef.h>
#include <stdint.h>

#include "config.h"

namespace proto {

enum Realtime : uint8_t {
  RT_STATUS = '?',
  RT_HOLD = '!',
  RT_RESUME = '~',
  RT_ESTOP = 0x18,
};

enum Error : uint8_t {
  E_NONE = 0,
  E_CHECKSUM = 1,
  E_SYNTAX = 2,
  E_BAD_VALUE = 3,
  E_SOFT_LIMIT = 4,
  E_ALARM = 5,
  E_BUSY = 6,
  E_NOT_HOMED = 7,
  E_OVERFLOW = 8,
  E_UNKNOWN_SETTING = 9,
  E_ESTOP_ACTIVE = 10,
  E_HOMING_FAILED = 11,
};

const char* error_text(uint8_t code);

// The frame check: CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320, initial value and
// final XOR 0xFFFFFFFF; zlib's crc32) of s[0..n). "123456789" -> 0xCBF43926. Unlike the
// XOR of protocol 1 it sees swapped bytes: PROTOCOL.md says what it is shown to catch.
uint32_t crc32(const char* s, size_t n);

// Hex digits of the frame check after the '*'.
#define CHECK_DIGITS 8

bool is_realtime(uint8_t byte);

// Assembles lines from received bytes; realtime bytes are reported separately.
class LineReader {
 public:
  enum Event : uint8_t { NONE, LINE, REALTIME, OVERFLOW };
  // Feed one byte. LINE: line() holds the NUL-terminated line (without CR/LF).
  Event feed(uint8_t byte);
  const char* line() const { return buf_; }
  uint8_t realtime() const { return realtime_; }

 private:
  char buf_[LINE_MAX + 1] = {0};
  uint8_t len_ = 0;
  bool overflowed_ = false;
  uint8_t realtime_ = 0;
};

#define MAX_ARGS 6

struct Command {
  int32_t seq;          // -1 when it could not be parsed
  char name[12];
  uint8_t argc;
  char args[MAX_ARGS][16];
};

// Parse "N<seq> NAME args...*HHHHHHHH". Returns E_NONE or the error to report;
// cmd->seq is set whenever the sequence number parsed. Nothing of a line whose frame
// check fails is used but its sequence number (for the refusal).
uint8_t parse_line(const char* line, Command* cmd);

// Write `thousandths` / 1000 as decimal text with three decimals ("-57.498", "0.000"),
// NUL-terminated; returns the end (the NUL). Integer arithmetic only: AVR's float printing
// costs about a millisecond per number, which the 1 kHz sample stream cannot spare.
char* format_fixed3(char* out, int32_t thousandths);

// Write `value` in decimal, NUL-terminated; returns the end (the NUL).
char* format_uint(char* out, uint32_t value);

// Write the low `digits` hex digits of `value`, upper case, not terminated; returns the end.
char* format_hex(char* out, uint32_t value, uint8_t digits);

// Strict decimal number ("-12.5", "3", ".5"; "1e-3", "+1", "nan" not allowed), at most
// NUMBER_INT_DIGITS digits before the point and NUMBER_FRAC_DIGITS after it. Returns
// false if malformed or too long.
#define NUMBER_INT_DIGITS 6
#define NUMBER_FRAC_DIGITS 6
bool parse_number(const char* text, float* out);

}  // namespace proto
