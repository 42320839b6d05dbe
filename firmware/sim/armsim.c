/*
 * armsim: the colonypick arm firmware in simavr, as a serial port.
 *
 *   armsim [--pulses] [--link PATH] [--auto-reset] [--port B] [--pins 0,1,2,3,4] [--no-throttle]
 *          firmware.elf
 *
 * Runs the ELF as an ATmega328P at 16 MHz, bridges UART0 to a pseudo-terminal and prints
 *   pty /dev/pts/N
 * as its first line on stdout. With --link PATH it also points the symlink PATH at it (a stable
 * name across restarts; the stock uart_pty part always rewrites one fixed link, this does not).
 * With --pulses, every change of a channel's pulse width is printed as
 *   pulse <ch> <width_us> <sim_time_s>
 * the end of every host line handed to the UART as
 *   rx <sim_time_s>
 * and every 100 ms of simulated time `t <sim_time_s>`
 * measured from the pin edges in simulated cycles (the timer registers are rewritten at every
 * interrupt and tell nothing). Simulated time is throttled to wall-clock time, so servo speeds and
 * serial latencies are the real ones. SIGINT/SIGTERM end it cleanly (no uart_pty_stop, which
 * hangs under a signal handler).
 *
 * The cable, for the tests: SIGUSR1 pulls it (the pty is closed, so the host's port fails at
 * once, and the --link symlink removed; the firmware runs on, hearing nothing, and what it sends
 * is lost) and prints `unplugged`; SIGUSR2 plugs it back (a new pty, the link pointed at it) and
 * prints `pty /dev/pts/M` again. With --auto-reset the firmware is reset whenever a host opens
 * the pty, as an Uno is by the DTR pulse of its USB chip on every open of the port; armsim then
 * keeps no handle of the pty's slave side itself, so it can tell when the host has it open.
 *
 * The bridge is written here on openpty() rather than libsimavrparts' uart_pty for those reasons.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_time.h>

#define MAX_CH 8
#define TICK_US 1000 /* how often simulated time meets wall time and the pty is polled */
#define MAX_LAG_NS 200000000LL /* beyond this behind wall time, stop trying to catch up */

static volatile sig_atomic_t stop_requested;
static volatile sig_atomic_t unplug_requested, plug_requested;
static avr_t *avr;
static int master_fd = -1, slave_fd = -1;
static int throttle = 1;
static int report_pulses;
static int auto_reset;
static int host_open; /* --auto-reset: a host holds the pty's slave side open */
static int reset_requested;
static const char *link_path;

static int nch;
static int pins[MAX_CH];
static avr_cycle_count_t rise_cycle[MAX_CH];
static double last_width[MAX_CH];

static avr_irq_t *uart_in_irq;
static int uart_xoff;
static uint8_t inq[4096];
static size_t inq_head, inq_len;

static int64_t t0_ns;

static int64_t now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void on_signal(int sig)
{
	(void)sig;
	stop_requested = 1;
}

static void on_cable(int sig)
{
	if (sig == SIGUSR1) {
		unplug_requested = 1;
	} else {
		plug_requested = 1;
	}
}

static void uart_push(void)
{
	while (!uart_xoff && inq_len) {
		uint8_t c = inq[inq_head];
		inq_head = (inq_head + 1) % sizeof(inq);
		inq_len--;
		avr_raise_irq(uart_in_irq, c);
		if (report_pulses && c == '\n') {
			/* the end of a host line reached the UART: when the host last spoke */
			printf("rx %.6f\n", (double)avr->cycle / (double)avr->frequency);
			fflush(stdout);
		}
	}
}

static void on_xon(avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)value;
	(void)param;
	uart_xoff = 0;
	uart_push();
}

static void on_xoff(avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)value;
	(void)param;
	uart_xoff = 1;
}

static void on_uart_out(avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	uint8_t c = (uint8_t)value;
	/* nobody reading (no host, or the cable pulled): drop, as a real UART with no cable would */
	if (master_fd < 0 || (auto_reset && !host_open)) {
		return;
	}
	if (write(master_fd, &c, 1) < 0 && errno != EAGAIN) {
		/* the pty is gone; nothing to do but keep simulating */
	}
}

static void on_pin(avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	int ch = (int)(intptr_t)param;
	if (value) {
		rise_cycle[ch] = avr->cycle;
		return;
	}
	if (!rise_cycle[ch]) {
		return;
	}
	double us = (double)(avr->cycle - rise_cycle[ch]) * 1e6 / (double)avr->frequency;
	rise_cycle[ch] = 0;
	if (report_pulses && (us - last_width[ch] > 0.05 || last_width[ch] - us > 0.05)) {
		last_width[ch] = us;
		printf("pulse %d %.3f %.6f\n", ch, us, (double)avr->cycle / (double)avr->frequency);
		fflush(stdout);
	}
}

/* --auto-reset: the master reads EIO while no host holds the slave side open; the first read
 * that does not is a host that opened the port, and the Uno's DTR pulse resets the MCU */
static void host_seen(int open_now)
{
	if (open_now && !host_open) {
		reset_requested = 1;
	}
	host_open = open_now;
}

static void read_pty(void)
{
	if (master_fd < 0) {
		return; /* the cable is out */
	}
	while (inq_len < sizeof(inq)) {
		uint8_t buf[256];
		size_t room = sizeof(inq) - inq_len;
		ssize_t n = read(master_fd, buf, room < sizeof(buf) ? room : sizeof(buf));
		if (auto_reset) {
			host_seen(n > 0 || (n < 0 && errno == EAGAIN));
		}
		if (n <= 0) {
			break;
		}
		for (ssize_t i = 0; i < n; i++) {
			inq[(inq_head + inq_len) % sizeof(inq)] = buf[i];
			inq_len++;
		}
	}
	uart_push();
}

/* Every TICK_US of simulated time: poll the pty and hold simulated time to wall time. */
static avr_cycle_count_t on_tick(avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)param;
	static unsigned ticks;
	if (report_pulses && ++ticks % 100 == 0) {
		/* the simulated clock, for waits on simulated time (the host's may run ahead) */
		printf("t %.3f\n", (double)a->cycle / (double)a->frequency);
		fflush(stdout);
	}
	read_pty();
	if (throttle) {
		int64_t sim_ns = (int64_t)avr_cycles_to_nsec(a, a->cycle);
		int64_t wall_ns = now_ns() - t0_ns;
		if (wall_ns - sim_ns > MAX_LAG_NS) {
			t0_ns += wall_ns - sim_ns - MAX_LAG_NS; /* a loaded host: drift rather than race */
		} else if (sim_ns > wall_ns) {
			int64_t wait = sim_ns - wall_ns;
			struct timespec ts = {(time_t)(wait / 1000000000LL), (long)(wait % 1000000000LL)};
			/* no fd while no host can send: a hung-up master polls ready at once */
			int fd = (master_fd >= 0 && (!auto_reset || host_open)) ? master_fd : -1;
			struct pollfd pfd = {fd, POLLIN, 0};
			if (ppoll(&pfd, 1, &ts, NULL) > 0) {
				read_pty(); /* input wakes us early: latency stays at a tick, not a frame */
			}
		}
	}
	return when + avr_usec_to_cycles(a, TICK_US);
}

/* simavr's own sleep callback would usleep on top of our throttle */
static void on_sleep(avr_t *a, avr_cycle_count_t how_long)
{
	(void)a;
	(void)how_long;
}

static void usage(void)
{
	fprintf(stderr,
		"usage: armsim [--pulses] [--link PATH] [--auto-reset] [--port B] [--pins 0,1,2,3,4] "
		"[--no-throttle] firmware.elf\n");
}

/* A new pty (raw), the link pointed at it, and its `pty` line on stdout; 0 when done. */
static int open_cable(void)
{
	struct termios tio;
	if (openpty(&master_fd, &slave_fd, NULL, NULL, NULL) < 0) {
		perror("armsim: openpty");
		return -1;
	}
	tcgetattr(slave_fd, &tio);
	cfmakeraw(&tio);
	tcsetattr(slave_fd, TCSANOW, &tio);
	fcntl(master_fd, F_SETFL, fcntl(master_fd, F_GETFL) | O_NONBLOCK);
	char pty[64];
	snprintf(pty, sizeof(pty), "%s", ttyname(slave_fd));
	if (link_path) {
		unlink(link_path);
		if (symlink(pty, link_path) < 0) {
			perror("armsim: symlink");
			return -1;
		}
	}
	if (auto_reset) {
		/* the host's open must be the only one, so that its open and close can be seen */
		close(slave_fd);
		slave_fd = -1;
		host_open = 0;
	}
	inq_len = 0;
	printf("pty %s\n", pty);
	fflush(stdout);
	return 0;
}

/* The cable pulled: the host's port fails at once (its pty is gone), the link goes. */
static void close_cable(void)
{
	if (link_path) {
		unlink(link_path);
	}
	if (master_fd >= 0) {
		close(master_fd);
	}
	if (slave_fd >= 0) {
		close(slave_fd);
	}
	master_fd = slave_fd = -1;
	host_open = 0;
	inq_len = 0;
	printf("unplugged\n");
	fflush(stdout);
}

int main(int argc, char **argv)
{
	const char *elf = NULL;
	const char *pin_list = "0,1,2,3,4";
	char port_name = 'B';
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--pulses")) {
			report_pulses = 1;
		} else if (!strcmp(argv[i], "--auto-reset")) {
			auto_reset = 1;
		} else if (!strcmp(argv[i], "--no-throttle")) {
			throttle = 0;
		} else if (!strcmp(argv[i], "--link") && i + 1 < argc) {
			link_path = argv[++i];
		} else if (!strcmp(argv[i], "--pins") && i + 1 < argc) {
			pin_list = argv[++i];
		} else if (!strcmp(argv[i], "--port") && i + 1 < argc) {
			port_name = argv[++i][0];
		} else if (argv[i][0] == '-') {
			usage();
			return 2;
		} else {
			elf = argv[i];
		}
	}
	if (!elf) {
		usage();
		return 2;
	}
	for (const char *p = pin_list; *p && nch < MAX_CH;) {
		pins[nch++] = atoi(p);
		p = strchr(p, ',');
		if (!p) {
			break;
		}
		p++;
	}

	elf_firmware_t fw;
	memset(&fw, 0, sizeof(fw));
	/* the ELF loader chats on stdout, which is reserved for the pty line and pulses */
	fflush(stdout);
	int saved_stdout = dup(1);
	dup2(2, 1);
	int rc = elf_read_firmware(elf, &fw);
	fflush(stdout);
	dup2(saved_stdout, 1);
	close(saved_stdout);
	if (rc != 0) {
		fprintf(stderr, "armsim: cannot read %s\n", elf);
		return 1;
	}
	strcpy(fw.mmcu, "atmega328p");
	fw.frequency = 16000000;
	avr = avr_make_mcu_by_name(fw.mmcu);
	if (!avr) {
		fprintf(stderr, "armsim: no atmega328p in this simavr\n");
		return 1;
	}
	avr_init(avr);
	avr_load_firmware(avr, &fw);
	avr->frequency = fw.frequency;
	avr->sleep = on_sleep;
	avr->log = LOG_ERROR;


	uint32_t uflags = 0;
	avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &uflags);
	uflags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &uflags);
	uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
				on_uart_out, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
				on_xon, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
				on_xoff, NULL);
	for (int i = 0; i < nch; i++) {
		avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port_name), pins[i]),
					on_pin, (void *)(intptr_t)i);
		last_width[i] = -1.0;
	}

	struct sigaction sa;
	memset(&sa, 0, sizeof(sa));
	sa.sa_handler = on_signal;
	sigaction(SIGINT, &sa, NULL);
	sigaction(SIGTERM, &sa, NULL);
	sa.sa_handler = on_cable;
	sigaction(SIGUSR1, &sa, NULL);
	sigaction(SIGUSR2, &sa, NULL);
	signal(SIGPIPE, SIG_IGN);

	if (open_cable() < 0) {
		return 1;
	}

	t0_ns = now_ns();
	avr_cycle_timer_register_usec(avr, TICK_US, on_tick, NULL);
	int state = cpu_Running;
	uint32_t n = 0;
	while (!stop_requested) {
		state = avr_run(avr);
		if (state == cpu_Done || state == cpu_Crashed) {
			break;
		}
		if (unplug_requested) {
			unplug_requested = 0;
			if (master_fd >= 0) {
				close_cable();
			}
		}
		if (plug_requested) {
			plug_requested = 0;
			if (master_fd < 0 && open_cable() < 0) {
				break;
			}
		}
		if (reset_requested) {
			/* the DTR pulse of a host opening the port (--auto-reset): an external reset */
			reset_requested = 0;
			avr_reset(avr);
			avr->data[0x54] |= 0x02; /* MCUSR: EXTRF */
			inq_len = 0;
			uart_xoff = 0;
			avr_cycle_timer_register_usec(avr, TICK_US, on_tick, NULL);
		}
		/* a watchdog reset (avr_reset) drops every cycle timer, ours included: re-arm it */
		if (!(++n & 1023) && !avr_cycle_timer_status(avr, on_tick, NULL)) {
			avr_cycle_timer_register_usec(avr, TICK_US, on_tick, NULL);
		}
	}
	if (link_path) {
		unlink(link_path);
	}
	printf("exit %s\n", state == cpu_Crashed ? "crashed" : "stopped");
	fflush(stdout);
	if (master_fd >= 0) {
		close(master_fd);
	}
	if (slave_fd >= 0) {
		close(slave_fd);
	}
	return state == cpu_Crashed ? 1 : 0;
}
