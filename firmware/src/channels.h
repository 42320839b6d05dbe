/*
 * colonypick reference arm: the per-channel table compiled into the firmware.
 *
 * Positions on the wire and in here are servo angles in centidegrees (0..18000 = 0..180 deg of
 * the RC input). For the linear actuator "degrees" are the same RC scale: 0 = 1.0 ms (retracted),
 * 180 = 2.0 ms (fully extended, 50 mm on an L16-50).
 *
 * HARD_LO/HARD_HI are the limits the firmware enforces whatever the host says: the host may only
 * narrow them (command L), never widen them. The syringe channel stops at 90 deg (25 mm) because
 * the reference 1 ml syringe is 20 mm long: pushing further would crack the barrel.
 */
#ifndef COLONYPICK_CHANNELS_H
#define COLONYPICK_CHANNELS_H

#include <stdint.h>

#define NCH 5

/* Arduino Uno D8..D12 = PB0..PB4: base_yaw, shoulder_pitch, elbow_pitch, wrist_pitch, plunger.
 * Not PD2/PD3: those are INT0/INT1, whose reset state (low-level trigger) also makes simavr poll
 * them every cycle while the pin is low, a 20x slowdown of the simulation. */
#define CH_PORT PORTB
#define CH_DDR DDRB
#define CH_PINS {0, 1, 2, 3, 4}

/* Pulse width [us] at 0 deg and at 180 deg. MG996R-class servos take 500..2500 us for their
 * 180 deg of travel; the Actuonix L16-R takes 1000..2000 us for its stroke. */
#define CH_PULSE_MIN_US {500, 500, 500, 500, 1000}
#define CH_PULSE_MAX_US {2500, 2500, 2500, 2500, 2000}

/* Hard limits [cdeg]. */
#define CH_HARD_LO {0, 0, 0, 0, 0}
#define CH_HARD_HI {18000, 18000, 18000, 18000, 9000}

/* Home (boot) position [cdeg]: servo centres, plunger retracted (syringe empty). */
#define CH_HOME {9000, 9000, 9000, 9000, 0}

/* Top speed [cdeg/s] and acceleration [cdeg/s^2]. A loaded MG996R at 5 V manages about
 * 300 deg/s unloaded; 120 deg/s with 400 deg/s^2 keeps a printed arm from whipping. The L16-R
 * (35:1) moves about 20 mm/s under load = 72 deg/s on the RC scale. The host may lower these
 * (command V), never raise them. */
#define CH_VMAX {12000, 12000, 12000, 12000, 7200}
#define CH_AMAX {40000, 40000, 40000, 40000, 30000}

#endif
