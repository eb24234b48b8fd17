// Pin map, timing and protocol constants of the bench firmware (Arduino Mega 2560).
// docs/HARDWARE.md explains the wiring; PROTOCOL.md the wire format.
#pragma once
#include <stdint.h>

#define FIRMWARE_VERSION "2.0.0"
#define PROTOCOL_VERSION 2
#define SERIAL_BAUD 500000UL

// Step generation tick (Timer1) and force sampling / safety tick (Timer3).
#define STEP_TICK_HZ 20000UL
#define SAMPLE_TICK_HZ 1000UL

#define LINE_MAX 96
#define SAMPLE_RING 128  // power of two
#define TARE_SAMPLES 16
#define SOFT_MARGIN_MM 0.5f  // soft limits stop this short of the homing switches

// Axes
#define AXIS_X 0
#define AXIS_Y 1
#define AXIS_Z 2
#define N_AXES 3

// PORTA: D22..D28. Step pins PA0..PA2, direction PA3..PA5, enable PA6 (HIGH = disabled).
#define STEP_PORT PORTA
#define STEP_DDR DDRA
#define STEP_BIT(axis) (1 << (axis))
#define DIR_BIT(axis) (1 << (3 + (axis)))
#define ENABLE_BIT (1 << 6)

// Limit switches, normally closed to GND with pull-ups: HIGH = triggered (or a broken wire).
// X_MIN D30 = PC7, Y_MIN D31 = PC6, Z_MAX D32 = PC5.
#define LIMIT_PIN PINC
#define LIMIT_PORT PORTC
#define LIMIT_DDR DDRC
#define LIMIT_BIT(axis) (1 << (7 - (axis)))
#define LIMIT_MASK (LIMIT_BIT(0) | LIMIT_BIT(1) | LIMIT_BIT(2))

// E-stop input D3 = PE5, normally closed: HIGH = pressed.
#define ESTOP_PIN PINE
#define ESTOP_PORT PORTE
#define ESTOP_DDR DDRE
#define ESTOP_BIT (1 << 5)

// Force sensor amplifier output on A0.
#define FORCE_ADC_CHANNEL 0
