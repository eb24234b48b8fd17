#include "protocol.h"

#include <string.h>

namespace proto {

const char* error_text(uint8_t code) {
  switch (code) {
    case E_CHECKSUM: return "checksum";
    case E_SYNTAX: return "syntax";
    case E_BAD_VALUE: return "bad_value";
    case E_SOFT_LIMIT: return "soft_limit";
    case E_ALARM: return "alarm";
    case E_BUSY: return "busy";
    case E_NOT_HOMED: return "not_homed";
    case E_OVERFLOW: return "overflow";
    case E_UNKNOWN_SETTING: return "unknown_setting";
    case E_ESTOP_ACTIVE: return "estop_active";
    case E_HOMING_FAILED: return "homing_failed";
    default: return "error";
  }
}

uint32_t crc32(const char* s, size_t n) {
  // Four bits at a time with a 16-entry table: a 96-byte line costs ~0.2 ms on the AVR.
  static const uint32_t NIBBLE[16] = {
      0x00000000UL, 0x1DB71064UL, 0x3B6E20C8UL, 0x26D930ACUL, 0x76DC4190UL, 0x6B6B51F4UL,
      0x4DB26158UL, 0x5005713CUL, 0xEDB88320UL, 0xF00F9344UL, 0xD6D6A3E8UL, 0xCB61B38CUL,
      0x9B64C2B0UL, 0x86D3D2D4UL, 0xA00AE278UL, 0xBDBDF21CUL};
  uint32_t crc = 0xFFFFFFFFUL;
  for (size_t i = 0; i < n; ++i) {
    crc ^= (uint8_t)s[i];
    crc = (crc >> 4) ^ NIBBLE[crc & 0x0F];
    crc = (crc >> 4) ^ NIBBLE[crc & 0x0F];
  }
  return crc ^ 0xFFFFFFFFUL;
}

bool is_realtime(uint8_t byte) {
  return byte == RT_STATUS || byte == RT_HOLD || byte == RT_RESUME || byte == RT_ESTOP;
}

LineReader::Event LineReader::feed(uint8_t byte) {
  if (is_realtime(byte)) {
    realtime_ = byte;
    return REALTIME;
  }
  if (byte == '\r') return NONE;
  if (byte == '\n') {
    buf_[len_] = 0;
    bool was_overflowed = overflowed_;
    len_ = 0;
    overflowed_ = false;
    return was_overflowed ? OVERFLOW : LINE;
  }
  if (len_ >= LINE_MAX) {
    overflowed_ = true;
    return NONE;
  }
  buf_[len_++] = (char)byte;
  return NONE;
}

static int hex_value(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

static bool parse_seq(const char* s, const char* end, int32_t* seq) {
  if (s >= end || *s != 'N') return false;
  ++s;
  if (s >= end) return false;
  int32_t v = 0;
  const char* start = s;
  while (s < end && *s >= '0' && *s <= '9') {
    v = v * 10 + (*s - '0');
    if (v > 65535) return false;
    ++s;
  }
  if (s == start || s >= end || *s != ' ') return false;
  *seq = v;
  return true;
}

uint8_t parse_line(const char* line, Command* cmd) {
  memset(cmd, 0, sizeof(*cmd));
  cmd->seq = -1;
  size_t n = strlen(line);
  const char* star = strrchr(line, '*');
  // The sequence number is echoed even when the checksum is bad, if it parses.
  int32_t seq = -1;
  if (parse_seq(line, line + (star ? (size_t)(star - line) : n), &seq)) cmd->seq = seq;
  if (star == nullptr || (size_t)(star - line) + 1 + CHECK_DIGITS != n) return E_CHECKSUM;
  uint32_t sent = 0;
  for (uint8_t i = 1; i <= CHECK_DIGITS; ++i) {
    int digit = hex_value(star[i]);
    if (digit < 0) return E_CHECKSUM;
    sent = (sent << 4) | (uint32_t)digit;
  }
  if (crc32(line, (size_t)(star - line)) != sent) return E_CHECKSUM;
  if (cmd->seq < 0) return E_SYNTAX;

  const char* p = strchr(line, ' ') + 1;  // after "N<seq> "
  const char* end = star;
  // command name
  uint8_t k = 0;
  while (p < end && *p != ' ') {
    if ((size_t)k + 1 >= sizeof(cmd->name)) return E_SYNTAX;
    char c = *p++;
    if (!((c >= 'A' && c <= 'Z') || c == '_')) return E_SYNTAX;
    cmd->name[k++] = c;
  }
  if (k == 0) return E_SYNTAX;
  while (p < end) {
    if (*p != ' ') return E_SYNTAX;
    ++p;
    if (p >= end || *p == ' ') return E_SYNTAX;
    if (cmd->argc >= MAX_ARGS) return E_SYNTAX;
    uint8_t m = 0;
    while (p < end && *p != ' ') {
      if ((size_t)m + 1 >= sizeof(cmd->args[0])) return E_SYNTAX;
      char c = *p++;
      if (c < 0x21 || c > 0x7e) return E_SYNTAX;
      cmd->args[cmd->argc][m++] = c;
    }
    cmd->argc++;
  }
  return E_NONE;
}

char* format_uint(char* out, uint32_t value) {
  char digits[10];
  uint8_t n = 0;
  while (value > 0xFFFFUL) {  // 32-bit division only while the value needs it
    uint32_t q = value / 10;
    digits[n++] = (char)('0' + (uint8_t)(value - q * 10));
    value = q;
  }
  uint16_t small = (uint16_t)value;
  do {
    uint16_t q = small / 10;
    digits[n++] = (char)('0' + (uint8_t)(small - q * 10));
    small = q;
  } while (small);
  while (n) *out++ = digits[--n];
  *out = 0;
  return out;
}

char* format_fixed3(char* out, int32_t thousandths) {
  uint32_t magnitude = (uint32_t)thousandths;
  if (thousandths < 0) {
    *out++ = '-';
    magnitude = 0UL - magnitude;
  }
  uint32_t whole = magnitude / 1000;
  uint16_t fraction = (uint16_t)(magnitude - whole * 1000);
  out = format_uint(out, whole);
  *out++ = '.';
  out[2] = (char)('0' + fraction % 10);
  fraction /= 10;
  out[1] = (char)('0' + fraction % 10);
  out[0] = (char)('0' + fraction / 10);
  out += 3;
  *out = 0;
  return out;
}

char* format_hex(char* out, uint32_t value, uint8_t digits) {
  static const char HEX_DIGITS[] = "0123456789ABCDEF";
  for (uint8_t i = digits; i > 0; --i) {  // least significant digit first
    out[i - 1] = HEX_DIGITS[(uint8_t)value & 0xF];
    value >>= 4;
  }
  return out + digits;
}

bool parse_number(const char* text, float* out) {
  const char* s = text;
  bool negative = false;
  if (*s == '-') {
    negative = true;
    ++s;
  }
  if (*s == 0) return false;
  float value = 0.0f;
  uint8_t whole = 0, fraction = 0;
  while (*s >= '0' && *s <= '9') {
    if (++whole > NUMBER_INT_DIGITS) return false;
    value = value * 10.0f + (float)(*s - '0');
    ++s;
  }
  if (*s == '.') {
    ++s;
    float scale = 0.1f;
    while (*s >= '0' && *s <= '9') {
      if (++fraction > NUMBER_FRAC_DIGITS) return false;
      value += scale * (float)(*s - '0');
      scale *= 0.1f;
      ++s;
    }
  }
  if (*s != 0 || whole + fraction == 0) return false;
  *out = negative ? -value : value;
  return true;
}

}  // namespace proto
