/*
 * colonypick arm firmware for the Arduino Uno (ATmega328P, 16 MHz), plain avr-libc.
 *
 * - Timer1 generates the servo pulses: 5 channels one after another in a 20 ms (50 Hz) frame,
 *   0.5 us resolution. Every pin edge is written as the first thing of the compare ISR, from a
 *   value prepared by the previous ISR, so all edges share the same ISR latency and it cancels out.
 * - The UART ISRs re-enable interrupts as soon as they have touched the hardware, so a servo edge
 *   is never held back by more than their prologue (about 1 us).
 * - The main loop parses framed lines (see ../PROTOCOL.md), runs the motion profile once per servo
 *   frame (trapezoidal velocity: bounded acceleration, no step in velocity), streams status
 *   reports, feeds the watchdog and sleeps in between.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "channels.h"

#define FW_NAME "colonypick-arm"
#define FW_VERSION "1.0.0"
#define BAUD_UBRR 16 /* 115200 baud at 16 MHz with U2X (117647, +2.1 %, as the Arduino core) */
#define FRAME_TICKS 40000u /* 20 ms at 0.5 us per tick */
#define FRAME_HZ 50
#define DT 0.02f

#define LINE_MAX 72
#define REPLY_MAX 100

/* status flags */
#define F_WDT_RESET 0x01 /* the last reset was the watchdog: the loop hung */
#define F_UART_OVERRUN 0x02 /* bytes were lost (receive buffer full or line too long) */
#define F_STOPPED 0x04 /* held by a stop command until the next move */
#define F_BROWNOUT 0x08 /* the last reset was a brown-out: servo supply dragged Vcc down */
#define F_HOST_SILENT 0x10 /* a motion was stopped: no valid frame within the silence timeout */

/* host-silence watchdog: a motion with no valid frame for this long stops where it is */
#define SILENCE_MS_DEFAULT 1000
#define SILENCE_MS_MIN 100
#define SILENCE_MS_MAX 60000L

static const uint8_t ch_pin[NCH] = CH_PINS;
static const uint16_t ch_pmin[NCH] = CH_PULSE_MIN_US;
static const uint16_t ch_pmax[NCH] = CH_PULSE_MAX_US;
static const int16_t ch_hard_lo[NCH] = CH_HARD_LO;
static const int16_t ch_hard_hi[NCH] = CH_HARD_HI;
static const int16_t ch_home[NCH] = CH_HOME;
static const int16_t ch_vmax_hard[NCH] = CH_VMAX;
static const int32_t ch_amax_hard[NCH] = CH_AMAX;

/* ---- servo pulse generation (Timer1, compare A) ---- */
static volatile uint16_t pulse_ticks[NCH]; /* in use by the ISR */
static volatile uint16_t next_ticks[NCH]; /* written by the main loop */
static volatile uint8_t ticks_pending;
static volatile uint8_t frame_flag;
static volatile uint16_t frame_count;
static volatile uint8_t slot; /* channel whose pulse is high, NCH = gap until the next frame */
static volatile uint8_t next_port; /* CH_PORT value to write at the next compare */
static volatile uint16_t frame_t0;
static uint8_t port_idle;
static uint8_t all_mask;

ISR(TIMER1_COMPA_vect)
{
	CH_PORT = next_port; /* first: constant latency for every edge */
	uint16_t edge = OCR1A;
	uint8_t s = slot + 1;
	if (s > NCH) {
		s = 0;
	}
	if (s == 0) {
		if (ticks_pending) {
			for (uint8_t i = 0; i < NCH; i++) {
				pulse_ticks[i] = next_ticks[i];
			}
			ticks_pending = 0;
		}
		frame_t0 = edge;
		frame_flag = 1;
		frame_count++;
	}
	slot = s;
	if (s < NCH) {
		OCR1A = edge + pulse_ticks[s];
		uint8_t n = s + 1;
		next_port = (n < NCH) ? (uint8_t)(port_idle | (1 << ch_pin[n])) : port_idle;
	} else {
		OCR1A = frame_t0 + FRAME_TICKS;
		next_port = port_idle | (1 << ch_pin[0]);
	}
}

/* ---- UART ---- */
#define RX_SIZE 64
#define TX_SIZE 128
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;
static volatile uint8_t flags;

ISR(USART_RX_vect)
{
	uint8_t c = UDR0; /* clears RXC: only now may interrupts nest */
	sei();
	uint8_t h = (uint8_t)((rx_head + 1) % RX_SIZE);
	if (h == rx_tail) {
		flags |= F_UART_OVERRUN;
		return;
	}
	rx_buf[rx_head] = c;
	rx_head = h;
}

ISR(USART_UDRE_vect)
{
	UCSR0B &= (uint8_t)~(1 << UDRIE0); /* mask ourselves, then let the servo timer in */
	sei();
	if (tx_head != tx_tail) {
		UDR0 = tx_buf[tx_tail];
		tx_tail = (uint8_t)((tx_tail + 1) % TX_SIZE);
	}
	cli();
	if (tx_head != tx_tail) {
		UCSR0B |= (1 << UDRIE0);
	}
}

static void tx_byte(uint8_t c)
{
	uint8_t h = (uint8_t)((tx_head + 1) % TX_SIZE);
	while (h == tx_tail) {
		wdt_reset(); /* the ISR drains the ring: wait for room */
	}
	tx_buf[tx_head] = c;
	tx_head = h;
	uint8_t s = SREG;
	cli();
	UCSR0B |= (1 << UDRIE0);
	SREG = s;
}

static void tx_str(const char *s)
{
	while (*s) {
		tx_byte((uint8_t)*s++);
	}
}

static void tx_flush(void)
{
	while (tx_head != tx_tail || !(UCSR0A & (1 << UDRE0))) {
		wdt_reset();
	}
	/* let the last byte leave the shift register */
	UCSR0A |= (1 << TXC0);
	while (!(UCSR0A & (1 << TXC0))) {
	}
}

/* ---- CRC-8 (poly 0x07, init 0x00, no reflection: CRC-8/SMBUS) ---- */
static uint8_t crc8_update(uint8_t crc, uint8_t c)
{
	crc ^= c;
	for (uint8_t i = 0; i < 8; i++) {
		crc = (crc & 0x80) ? (uint8_t)((crc << 1) ^ 0x07) : (uint8_t)(crc << 1);
	}
	return crc;
}

/* ---- reply building ---- */
static char reply[REPLY_MAX]; /* the last reply to a host frame, kept for re-acks */
static char stream[REPLY_MAX]; /* unsolicited status reports */
static uint8_t rlen;
static char *rbuf;

static void r_begin(char *buf, uint16_t seq, char type)
{
	rbuf = buf;
	rlen = 0;
	rbuf[rlen++] = '$';
	utoa(seq, rbuf + rlen, 10);
	rlen += (uint8_t)strlen(rbuf + rlen);
	rbuf[rlen++] = ' ';
	rbuf[rlen++] = type;
}

static void r_str(const char *s)
{
	rbuf[rlen++] = ' ';
	while (*s && rlen < REPLY_MAX - 6) {
		rbuf[rlen++] = *s++;
	}
}

static void r_int(int32_t v)
{
	char tmp[12];
	ltoa(v, tmp, 10);
	r_str(tmp);
}

static void r_hex(uint8_t v)
{
	char tmp[3];
	static const char hx[] = "0123456789ABCDEF";
	tmp[0] = hx[v >> 4];
	tmp[1] = hx[v & 15];
	tmp[2] = 0;
	r_str(tmp);
}

static void r_end_send(void)
{
	uint8_t crc = 0;
	for (uint8_t i = 1; i < rlen; i++) {
		crc = crc8_update(crc, (uint8_t)rbuf[i]);
	}
	static const char hx[] = "0123456789ABCDEF";
	rbuf[rlen++] = '*';
	rbuf[rlen++] = hx[crc >> 4];
	rbuf[rlen++] = hx[crc & 15];
	rbuf[rlen++] = '\n';
	rbuf[rlen] = 0;
	tx_str(rbuf);
}

/* ---- motion ---- */
static float pos[NCH]; /* cdeg */
static float vel[NCH]; /* cdeg/s */
static int16_t target[NCH]; /* cdeg */
static float vcruise[NCH]; /* cdeg/s for the current move */
static int16_t lim_lo[NCH], lim_hi[NCH]; /* soft limits, inside the hard ones */
static int16_t vmax[NCH];
static int32_t amax[NCH];
static uint8_t moving_mask;
static uint8_t stream_div; /* frames between status reports, 0 = off */
static uint8_t stream_cnt;
static uint16_t silence_limit = SILENCE_MS_DEFAULT / 20; /* in servo frames (20 ms) */
static uint16_t silence_frames; /* servo frames since the last valid host frame */

static uint16_t pos_to_ticks(uint8_t ch, float p)
{
	float us = (float)ch_pmin[ch] + (float)(ch_pmax[ch] - ch_pmin[ch]) * p / 18000.0f;
	return (uint16_t)(us * 2.0f + 0.5f);
}

static void motion_tick(void)
{
	uint8_t mask = 0;
	for (uint8_t i = 0; i < NCH; i++) {
		float e = (float)target[i] - pos[i];
		float a = (float)amax[i];
		if (fabsf(e) < 0.5f && fabsf(vel[i]) <= a * DT) {
			pos[i] = (float)target[i];
			vel[i] = 0.0f;
			continue;
		}
		float dir = (e > 0.0f) ? 1.0f : -1.0f;
		/* The fastest speed to apply now from which steps of a*DT down still stop on the
		 * target: m steps cover a*DT^2*m(m+1)/2 (the continuous sqrt(2ae) lags by a step
		 * and would end in a jump in velocity). */
		float m = 0.5f * (sqrtf(1.0f + 8.0f * fabsf(e) / (a * DT * DT)) - 1.0f);
		float vb = m * a * DT;
		float vd = dir * ((vb < vcruise[i]) ? vb : vcruise[i]);
		float dv = vd - vel[i];
		float dvmax = a * DT;
		if (dv > dvmax) {
			dv = dvmax;
		} else if (dv < -dvmax) {
			dv = -dvmax;
		}
		vel[i] += dv;
		pos[i] += vel[i] * DT;
		if (((float)target[i] - pos[i]) * dir < 0.0f && vel[i] * dir > 0.0f) {
			pos[i] = (float)target[i]; /* overshoot within one tick: land on the target */
			vel[i] = 0.0f;
			continue;
		}
		mask |= (uint8_t)(1 << i);
	}
	moving_mask = mask;
	if (!ticks_pending) {
		for (uint8_t i = 0; i < NCH; i++) {
			next_ticks[i] = pos_to_ticks(i, pos[i]);
		}
		ticks_pending = 1;
	}
}

/* Cruise speed so a channel covers d [cdeg] in t [s] with acceleration a (trapezoid), capped
 * at v_cap. Returns the move time that speed gives. */
static float plan_channel(float d, float t, float a, float v_cap, float *v_out)
{
	float v = v_cap;
	if (t > 0.0f) {
		float disc = a * a * t * t - 4.0f * a * d;
		if (disc >= 0.0f) {
			float vt = (a * t - sqrtf(disc)) * 0.5f;
			if (vt < v) {
				v = vt;
			}
		}
	}
	if (v < 1.0f) {
		v = 1.0f;
	}
	*v_out = v;
	if (d >= v * v / a) {
		return d / v + v / a;
	}
	return 2.0f * sqrtf(d / a);
}

/* Stop every channel where it is, at once, and hold there (the targets become the positions). */
static void hold_here(void)
{
	for (uint8_t i = 0; i < NCH; i++) {
		target[i] = (int16_t)lroundf(pos[i]);
		pos[i] = (float)target[i];
		vel[i] = 0.0f;
	}
	moving_mask = 0;
	flags |= F_STOPPED;
}

/* Once per servo frame: a motion that has heard no valid host frame for the silence timeout
 * stops where it is (a host that crashed, hung or lost its cable must not leave the arm
 * running to a target it can no longer watch). */
static void silence_tick(void)
{
	if (silence_frames < 0xFFFF) {
		silence_frames++;
	}
	if (moving_mask && silence_frames >= silence_limit) {
		hold_here();
		flags |= F_HOST_SILENT;
	}
}

/* ---- status ---- */
static void put_status(void)
{
	r_hex(flags);
	r_hex(moving_mask);
	for (uint8_t i = 0; i < NCH; i++) {
		r_int(lroundf(pos[i]));
		r_int(target[i]);
	}
}

/* ---- command parsing ---- */
static const char *ap; /* argument cursor */

/* Parse one space-separated signed decimal argument. Returns 0 when there is none or it is bad. */
static uint8_t arg_int(int32_t *out)
{
	if (*ap != ' ') {
		return 0;
	}
	ap++;
	uint8_t neg = 0;
	if (*ap == '-') {
		neg = 1;
		ap++;
	}
	if (*ap < '0' || *ap > '9') {
		return 0;
	}
	int32_t v = 0;
	uint8_t n = 0;
	while (*ap >= '0' && *ap <= '9') {
		if (++n > 7) {
			return 0;
		}
		v = v * 10 + (*ap - '0');
		ap++;
	}
	*out = neg ? -v : v;
	return 1;
}

static uint16_t last_seq;
static uint8_t last_crc;
static uint8_t have_last;

static void nack(uint16_t seq, const char *code)
{
	r_begin(reply, seq, 'N');
	r_str(code);
	r_end_send();
}

/* A frame-level refusal (seq 0): built apart so the cached reply for re-acks survives. */
static void nack0(const char *code)
{
	r_begin(stream, 0, 'N');
	r_str(code);
	r_end_send();
}

static void reboot(void)
{
	tx_flush();
	cli();
	wdt_enable(WDTO_15MS);
	for (;;) {
	}
}

static void execute(uint16_t seq, char cmd)
{
	int32_t a1, a2, a3;
	switch (cmd) {
	case 'P':
		if (*ap) {
			break;
		}
		r_begin(reply, seq, 'A');
		r_str("P");
		r_end_send();
		return;
	case 'I':
		if (*ap) {
			break;
		}
		r_begin(reply, seq, 'A');
		r_str("I " FW_NAME " " FW_VERSION);
		r_int(NCH);
		r_int(FRAME_HZ);
		r_end_send();
		return;
	case 'C':
		if (!arg_int(&a1) || *ap) {
			break;
		}
		if (a1 < 0 || a1 >= NCH) {
			nack(seq, "channel");
			return;
		}
		r_begin(reply, seq, 'A');
		r_str("C");
		r_int(a1);
		r_int(ch_pmin[a1]);
		r_int(ch_pmax[a1]);
		r_int(ch_hard_lo[a1]);
		r_int(ch_hard_hi[a1]);
		r_int(lim_lo[a1]);
		r_int(lim_hi[a1]);
		r_int(vmax[a1]);
		r_int(amax[a1]);
		r_int(ch_home[a1]);
		r_end_send();
		return;
	case 'L':
		if (!arg_int(&a1) || !arg_int(&a2) || !arg_int(&a3) || *ap) {
			break;
		}
		if (a1 < 0 || a1 >= NCH) {
			nack(seq, "channel");
			return;
		}
		if (a2 > a3 || a2 < ch_hard_lo[a1] || a3 > ch_hard_hi[a1]) {
			nack(seq, "limit");
			return;
		}
		lim_lo[a1] = (int16_t)a2;
		lim_hi[a1] = (int16_t)a3;
		r_begin(reply, seq, 'A');
		r_str("L");
		r_int(a1);
		r_int(a2);
		r_int(a3);
		r_end_send();
		return;
	case 'V':
		if (!arg_int(&a1) || !arg_int(&a2) || !arg_int(&a3) || *ap) {
			break;
		}
		if (a1 < 0 || a1 >= NCH) {
			nack(seq, "channel");
			return;
		}
		if (a2 < 100 || a3 < 100) {
			break;
		}
		/* the host may slow a channel down, never beyond what the hardware was rated for */
		vmax[a1] = (int16_t)((a2 < ch_vmax_hard[a1]) ? a2 : ch_vmax_hard[a1]);
		amax[a1] = (a3 < ch_amax_hard[a1]) ? a3 : ch_amax_hard[a1];
		r_begin(reply, seq, 'A');
		r_str("V");
		r_int(a1);
		r_int(vmax[a1]);
		r_int(amax[a1]);
		r_end_send();
		return;
	case 'M': {
		int32_t ms;
		int16_t tgt[NCH];
		uint8_t sel = 0;
		if (!arg_int(&ms) || ms < 0 || ms > 600000L) {
			break;
		}
		while (*ap) {
			if (!arg_int(&a1) || !arg_int(&a2)) {
				goto bad_args;
			}
			if (a1 < 0 || a1 >= NCH || (sel & (1 << a1))) {
				nack(seq, "channel");
				return;
			}
			if (a2 < lim_lo[a1] || a2 > lim_hi[a1]) {
				nack(seq, "limit"); /* nothing moves: the whole command is refused */
				return;
			}
			sel |= (uint8_t)(1 << a1);
			tgt[a1] = (int16_t)a2;
		}
		if (!sel) {
			break;
		}
		if (flags & F_HOST_SILENT) {
			nack(seq, "silent"); /* stopped for a silent host: it acknowledges (F) first */
			return;
		}
		float t = (float)ms * 0.001f;
		float tmax = 0.0f;
		for (uint8_t i = 0; i < NCH; i++) {
			if (!(sel & (1 << i))) {
				continue;
			}
			float v;
			float d = fabsf((float)tgt[i] - pos[i]);
			float ti = plan_channel(d, t, (float)amax[i], (float)vmax[i], &v);
			vcruise[i] = v;
			target[i] = tgt[i];
			if (d >= 0.5f || vel[i] != 0.0f) {
				moving_mask |= (uint8_t)(1 << i); /* a status right after the ack says so */
			}
			if (ti > tmax) {
				tmax = ti;
			}
		}
		flags &= (uint8_t)~F_STOPPED;
		r_begin(reply, seq, 'A');
		r_str("M");
		r_int(lroundf(tmax * 1000.0f));
		r_end_send();
		return;
	}
	case 'H':
		if (*ap) {
			break;
		}
		hold_here();
		r_begin(reply, seq, 'A');
		r_str("H");
		r_end_send();
		return;
	case 'S':
		if (*ap) {
			break;
		}
		r_begin(reply, seq, 'S');
		put_status();
		r_end_send();
		return;
	case 'R':
		if (!arg_int(&a1) || *ap || a1 < 0 || a1 > FRAME_HZ) {
			break;
		}
		stream_div = (a1 == 0) ? 0 : (uint8_t)(FRAME_HZ / a1);
		stream_cnt = 0;
		r_begin(reply, seq, 'A');
		r_str("R");
		r_int(a1);
		r_end_send();
		return;
	case 'F': /* clear latched fault flags */
		if (*ap) {
			break;
		}
		flags &= (uint8_t)~(F_WDT_RESET | F_UART_OVERRUN | F_BROWNOUT | F_HOST_SILENT);
		r_begin(reply, seq, 'A');
		r_str("F");
		r_end_send();
		return;
	case 'W': /* host-silence timeout [ms]; without an argument: report it */
		if (*ap) {
			if (!arg_int(&a1) || *ap || a1 < SILENCE_MS_MIN || a1 > SILENCE_MS_MAX) {
				break;
			}
			silence_limit = (uint16_t)((a1 + 19) / 20);
		}
		r_begin(reply, seq, 'A');
		r_str("W");
		r_int((int32_t)silence_limit * 20);
		r_end_send();
		return;
#ifdef COLONYPICK_TEST_HOOKS
	case 'Z': /* test builds only: hang the main loop with interrupts on */
		if (*ap) {
			break;
		}
		r_begin(reply, seq, 'A');
		r_str("Z");
		r_end_send();
		tx_flush();
		for (;;) {
			/* the servo and UART interrupts still run; only the 250 ms watchdog ends this */
		}
#endif
	case 'X':
		if (*ap) {
			break;
		}
		r_begin(reply, seq, 'A');
		r_str("X");
		r_end_send();
		reboot();
		return;
	default:
		nack(seq, "cmd");
		return;
	}
bad_args:
	nack(seq, "args");
}

static int8_t hexval(char c)
{
	if (c >= '0' && c <= '9') {
		return (int8_t)(c - '0');
	}
	if (c >= 'A' && c <= 'F') {
		return (int8_t)(c - 'A' + 10);
	}
	if (c >= 'a' && c <= 'f') {
		return (int8_t)(c - 'a' + 10);
	}
	return -1;
}

/* line holds the frame without '$' and without the line end */
static void process_line(char *line, uint8_t len)
{
	if (len < 4 || line[len - 3] != '*') {
		nack0("frame");
		return;
	}
	int8_t h = hexval(line[len - 2]);
	int8_t l = hexval(line[len - 1]);
	if (h < 0 || l < 0) {
		nack0("frame");
		return;
	}
	uint8_t want = (uint8_t)((h << 4) | l);
	uint8_t crc = 0;
	for (uint8_t i = 0; i < len - 3; i++) {
		crc = crc8_update(crc, (uint8_t)line[i]);
	}
	if (crc != want) {
		nack0("crc"); /* the seq of a corrupt frame cannot be trusted */
		return;
	}
	line[len - 3] = 0;
	const char *p = line;
	uint32_t seq = 0;
	uint8_t nd = 0;
	while (*p >= '0' && *p <= '9') {
		seq = seq * 10 + (uint32_t)(*p - '0');
		p++;
		if (++nd > 5) {
			break;
		}
	}
	if (nd == 0 || nd > 5 || seq > 65535UL || p[0] != ' ' || p[1] < 'A' || p[1] > 'Z') {
		nack0("frame");
		return;
	}
	if (have_last && (uint16_t)seq == last_seq && crc == last_crc) {
		silence_frames = 0;
		tx_str(reply); /* a retransmission: answer again, do not execute again */
		return;
	}
	silence_frames = 0; /* a valid frame: the host is alive (a retransmission too, above) */
	char cmd = p[1];
	ap = p + 2;
	execute((uint16_t)seq, cmd);
	last_seq = (uint16_t)seq;
	last_crc = crc;
	have_last = 1;
}

static char line[LINE_MAX];
static uint8_t line_len;
static uint8_t in_frame;
static uint8_t line_junk; /* bytes outside a frame, or an overlong frame */

static void rx_char(char c)
{
	if (c == '\r') {
		return;
	}
	if (c == '\n') {
		if (in_frame && !line_junk) {
			process_line(line, line_len);
		} else if (line_junk == 2) {
			flags |= F_UART_OVERRUN;
			nack0("long");
		} else if (line_junk || in_frame) {
			nack0("frame");
		}
		in_frame = 0;
		line_len = 0;
		line_junk = 0;
		return;
	}
	if (c == '$') {
		if (line_junk != 2) {
			line_junk = 0; /* a new frame: what came before it on the line is noise */
		}
		in_frame = 1;
		line_len = 0;
		return;
	}
	if (!in_frame || (uint8_t)c < 0x20 || (uint8_t)c > 0x7e) {
		/* outside a frame, or a control or 8-bit byte in one (a NUL would end the C string
		 * early and hide what follows it from the argument checks): noise */
		if (!line_junk) {
			line_junk = 1;
		}
		return;
	}
	if (line_len >= LINE_MAX - 1) {
		line_junk = 2;
		return;
	}
	line[line_len++] = c;
}

/* ---- boot ---- */
static uint8_t reset_cause __attribute__((section(".noinit")));

/* Runs before main: a watchdog reset leaves the watchdog on with its shortest timeout. */
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void)
{
	reset_cause = MCUSR;
	MCUSR = 0;
	wdt_disable();
}

int main(void)
{
	for (uint8_t i = 0; i < NCH; i++) {
		all_mask |= (uint8_t)(1 << ch_pin[i]);
		pos[i] = (float)ch_home[i];
		target[i] = ch_home[i];
		lim_lo[i] = ch_hard_lo[i];
		lim_hi[i] = ch_hard_hi[i];
		vmax[i] = ch_vmax_hard[i];
		amax[i] = ch_amax_hard[i];
		vcruise[i] = (float)vmax[i];
		pulse_ticks[i] = pos_to_ticks(i, pos[i]);
	}
	if (reset_cause & (1 << WDRF)) {
		flags |= F_WDT_RESET;
	}
	if (reset_cause & (1 << BORF)) {
		flags |= F_BROWNOUT;
	}
	CH_PORT &= (uint8_t)~all_mask;
	CH_DDR |= all_mask;
	port_idle = CH_PORT & (uint8_t)~all_mask;

	/* U2X before UBRR: the hardware does not mind the order, but simavr computes its byte time
	 * when UBRR is written, and without U2X set by then its link runs at half speed */
	UCSR0A = (1 << U2X0);
	UBRR0 = BAUD_UBRR;
	UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
	UCSR0B = (1 << RXEN0) | (1 << TXEN0) | (1 << RXCIE0);

	/* Timer1 free running at 2 MHz (prescaler 8), compare A schedules every edge */
	TCCR1A = 0;
	TCCR1B = (1 << CS11);
	slot = NCH;
	next_port = port_idle | (1 << ch_pin[0]);
	frame_t0 = TCNT1 + 200u - FRAME_TICKS;
	OCR1A = TCNT1 + 200u;
	TIFR1 = (1 << OCF1A);
	TIMSK1 = (1 << OCIE1A);

	wdt_enable(WDTO_250MS);
	sei();

	r_begin(stream, 0, 'B');
	r_str(FW_NAME " " FW_VERSION);
	r_hex(reset_cause);
	r_end_send();

	set_sleep_mode(SLEEP_MODE_IDLE);
	for (;;) {
		wdt_reset();
		while (rx_tail != rx_head) {
			char c = (char)rx_buf[rx_tail];
			rx_tail = (uint8_t)((rx_tail + 1) % RX_SIZE);
			rx_char(c);
		}
		if (frame_flag) {
			frame_flag = 0;
			motion_tick();
			silence_tick();
			if (stream_div && ++stream_cnt >= stream_div) {
				stream_cnt = 0;
				r_begin(stream, 0, 'S');
				put_status();
				r_end_send();
			}
		}
		cli();
		if (rx_tail == rx_head && !frame_flag) {
			sleep_enable();
			sei();
			sleep_cpu();
			sleep_disable();
		}
		sei();
	}
}
